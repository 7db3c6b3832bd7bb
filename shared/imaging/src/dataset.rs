//! A folder of images with a poses CSV: what a survey flight leaves on the camera's card, and
//! what `render` writes. Every error names the file, and the row where there is one.

use crate::geometry::CameraPose;
use crate::index::Bands;
use std::path::{Path, PathBuf};

/// The poses file of an image folder.
pub const POSES_FILE: &str = "poses.csv";
/// Columns of the poses file; `x_m`, `y_m` and `altitude_m` are required.
pub const COLUMNS: [&str; 8] = [
    "image",
    "t_s",
    "x_m",
    "y_m",
    "altitude_m",
    "yaw_deg",
    "roll_deg",
    "pitch_deg",
];

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error("{path}, row {line}: {reason}")]
    Row {
        path: PathBuf,
        line: usize,
        reason: String,
    },
}

/// One row of a poses file.
#[derive(Debug, Clone, PartialEq)]
pub struct ImagePose {
    /// Line of the poses file (1-based).
    pub line: usize,
    /// The image's file name, relative to the folder.
    pub image: Option<String>,
    pub t_s: Option<f64>,
    pub pose: CameraPose,
}

impl ImagePose {
    /// Its capture time: `t_s`, or without one row `k`'s slot at the camera rate.
    pub fn time_s(&self, k: usize, camera_rate_hz: f64) -> f64 {
        self.t_s.unwrap_or(k as f64 / camera_rate_hz)
    }
}

/// Reads a poses CSV (header row naming the columns in any order; `#` lines are comments).
pub fn read_poses(path: &Path) -> Result<Vec<ImagePose>, DatasetError> {
    let file_err = |reason: String| DatasetError::File {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(path).map_err(|e| file_err(e.to_string()))?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let mut reader = csv::ReaderBuilder::new()
        .comment(Some(b'#'))
        .trim(csv::Trim::All)
        .flexible(false)
        .from_reader(text.as_bytes());
    let header = reader
        .headers()
        .map_err(|e| file_err(format!("header: {e}")))?
        .clone();
    let names: Vec<&str> = header.iter().collect();
    let mut column = [None; COLUMNS.len()];
    for (i, n) in names.iter().enumerate() {
        let Some(k) = COLUMNS.iter().position(|c| c == n) else {
            return Err(file_err(format!(
                "unknown column `{n}` (expected {})",
                COLUMNS.join(", ")
            )));
        };
        if column[k].replace(i).is_some() {
            return Err(file_err(format!("column `{n}` appears twice")));
        }
    }
    for required in [2, 3, 4] {
        if column[required].is_none() {
            return Err(file_err(format!(
                "no `{}` column (the header names {})",
                COLUMNS[required],
                names.join(", ")
            )));
        }
    }
    let mut out = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| file_err(e.to_string()))?;
        let line = record.position().map_or(0, |p| p.line() as usize);
        let row_err = |reason: String| DatasetError::Row {
            path: path.to_path_buf(),
            line,
            reason,
        };
        let number = |k: usize| -> Result<Option<f64>, DatasetError> {
            let Some(i) = column[k] else { return Ok(None) };
            let text = record.get(i).unwrap_or("");
            let v: f64 = text
                .parse()
                .map_err(|_| row_err(format!("{} = `{text}`: not a number", COLUMNS[k])))?;
            if !v.is_finite() {
                return Err(row_err(format!("{} = {v}: must be finite", COLUMNS[k])));
            }
            Ok(Some(v))
        };
        let required = |k: usize| number(k).map(|v| v.unwrap_or(f64::NAN));
        let image = column[0].map(|i| record.get(i).unwrap_or("").to_string());
        if let Some(name) = &image
            && (name.is_empty() || Path::new(name).is_absolute() || name.contains(".."))
        {
            return Err(row_err(format!(
                "image = `{name}`: must name a file inside the folder"
            )));
        }
        let pose = CameraPose {
            x_m: required(2)?,
            y_m: required(3)?,
            altitude_m: required(4)?,
            yaw_deg: number(5)?.unwrap_or(0.0),
            roll_deg: number(6)?.unwrap_or(0.0),
            pitch_deg: number(7)?.unwrap_or(0.0),
        };
        if pose.altitude_m <= 0.0 {
            return Err(row_err(format!(
                "altitude_m = {}: the camera must be above the ground",
                pose.altitude_m
            )));
        }
        out.push(ImagePose {
            line,
            image,
            t_s: number(1)?,
            pose,
        });
    }
    Ok(out)
}

/// Checks that every row names an image that exists in `dir`, before anything is fused.
pub fn check_images(
    dir: &Path,
    poses_path: &Path,
    rows: &[ImagePose],
) -> Result<Vec<PathBuf>, DatasetError> {
    rows.iter()
        .map(|r| {
            let Some(name) = &r.image else {
                return Err(DatasetError::Row {
                    path: poses_path.to_path_buf(),
                    line: r.line,
                    reason: "no `image` column: an image survey needs each row's file".into(),
                });
            };
            let path = dir.join(name);
            if !path.is_file() {
                return Err(DatasetError::Row {
                    path: poses_path.to_path_buf(),
                    line: r.line,
                    reason: format!("image `{name}`: no such file in {}", dir.display()),
                });
            }
            Ok(path)
        })
        .collect()
}

/// An image's pixels as the `images` service carries them.
#[derive(Debug, Clone, PartialEq)]
pub struct RawImage {
    pub width: u32,
    pub height: u32,
    /// 1 to 4.
    pub bands: u32,
    /// 8 or 16.
    pub bits: u32,
    /// Row-major, bands interleaved, 16-bit samples little-endian.
    pub bytes: Vec<u8>,
}

/// Decodes one image file into its raw pixels (floating-point images are refused: no camera
/// of this kind writes them).
pub fn decode_raw(path: &Path) -> Result<RawImage, DatasetError> {
    use image::DynamicImage as D;
    let img = open(path)?;
    let (width, height) = (img.width(), img.height());
    let sixteen = |v: &[u16]| v.iter().flat_map(|s| s.to_le_bytes()).collect::<Vec<u8>>();
    let (bands, bits, bytes) = match &img {
        D::ImageLuma8(i) => (1, 8, i.as_raw().clone()),
        D::ImageLumaA8(i) => (2, 8, i.as_raw().clone()),
        D::ImageRgb8(i) => (3, 8, i.as_raw().clone()),
        D::ImageRgba8(i) => (4, 8, i.as_raw().clone()),
        D::ImageLuma16(i) => (1, 16, sixteen(i.as_raw())),
        D::ImageLumaA16(i) => (2, 16, sixteen(i.as_raw())),
        D::ImageRgb16(i) => (3, 16, sixteen(i.as_raw())),
        D::ImageRgba16(i) => (4, 16, sixteen(i.as_raw())),
        other => {
            return Err(DatasetError::File {
                path: path.to_path_buf(),
                reason: format!(
                    "{:?} samples: only 8- and 16-bit images go over the wire",
                    other.color()
                ),
            });
        }
    };
    Ok(RawImage {
        width,
        height,
        bands,
        bits,
        bytes,
    })
}

fn open(path: &Path) -> Result<image::DynamicImage, DatasetError> {
    let err = |reason: String| DatasetError::File {
        path: path.to_path_buf(),
        reason,
    };
    let reader = image::ImageReader::open(path)
        .map_err(|e| err(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| err(e.to_string()))?;
    if reader.format().is_none() {
        return Err(err("not a PNG, JPEG or TIFF image".into()));
    }
    reader
        .decode()
        .map_err(|e| err(format!("cannot decode: {e}")))
}

/// Decodes one image file (PNG, JPEG or TIFF, by its content).
pub fn decode(path: &Path) -> Result<Bands, DatasetError> {
    Ok(Bands::from_image(&open(path)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("terrain-imaging-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn reads_rows_in_any_column_order() {
        let p = write(
            "ok.csv",
            "# a flight\nyaw_deg,image,x_m,y_m,altitude_m,t_s\n90,a.png,1,2,8.5,0.5\n0,b.png,-1,-2,9,1.5\n",
        );
        let rows = read_poses(&p).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].image.as_deref(), Some("a.png"));
        assert_eq!(rows[0].pose.yaw_deg, 90.0);
        assert_eq!(rows[1].t_s, Some(1.5));
        assert_eq!(rows[1].line, 4);
    }

    #[test]
    fn bad_rows_are_named() {
        for (text, want) in [
            (
                "image,x_m,y_m,altitude_m\na.png,1,NaN,8\n",
                "row 2: y_m = NaN: must be finite",
            ),
            (
                "image,x_m,y_m,altitude_m\na.png,1,2,x\n",
                "row 2: altitude_m = `x`: not a number",
            ),
            (
                "image,x_m,y_m,altitude_m\n../a.png,1,2,3\n",
                "must name a file inside",
            ),
            (
                "image,x_m,y_m,altitude_m\na.png,1,2,-3\n",
                "above the ground",
            ),
            ("image,x_m,altitude_m\na.png,1,3\n", "no `y_m` column"),
            ("image,x_m,y_m,altitude_m,speed\n", "unknown column `speed`"),
            (
                "image,x_m,y_m,altitude_m\na.png,1,2\n",
                "found record with 3 fields",
            ),
        ] {
            let p = write("bad.csv", text);
            let e = read_poses(&p).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("bad.csv"), "{e}");
        }
    }
}
