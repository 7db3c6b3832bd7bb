//! File formats of the run directory and of user inputs: `.npy` arrays, grayscale PNG fields and
//! the poses CSV. Every error names the file and what was wrong with it.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error("{path}: expected a {expected_rows} x {expected_cols} array, found {found}")]
    Shape {
        path: PathBuf,
        expected_rows: usize,
        expected_cols: usize,
        found: String,
    },
    #[error("{path}: value at row {row}, col {col} is {value}, not a finite number")]
    NonFinite {
        path: PathBuf,
        row: usize,
        col: usize,
        value: f64,
    },
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> IoError {
    IoError::Io {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

fn format_err(path: &Path, reason: impl Into<String>) -> IoError {
    IoError::Format {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// A 2-D array in row-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array2 {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
}

/// Writes a row-major rows x cols f64 array as a C-order `.npy` file.
pub fn write_npy(path: &Path, rows: usize, cols: usize, data: &[f64]) -> Result<(), IoError> {
    assert_eq!(
        data.len(),
        rows * cols,
        "array length does not match its shape"
    );
    let file = File::create(path).map_err(|e| io_err(path, e))?;
    use npyz::WriterBuilder;
    let mut w = npyz::WriteOptions::<f64>::new()
        .default_dtype()
        .shape(&[rows as u64, cols as u64])
        .writer(BufWriter::new(file))
        .begin_nd()
        .map_err(|e| io_err(path, e))?;
    w.extend(data.iter().copied())
        .map_err(|e| io_err(path, e))?;
    w.finish().map_err(|e| io_err(path, e))
}

/// Reads a 2-D `.npy` array of f64 or f32 (C or Fortran order) into row-major f64.
pub fn read_npy(path: &Path) -> Result<Array2, IoError> {
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|e| io_err(path, e))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .map_err(|e| format_err(path, format!("not a valid .npy file ({e})")))?;
    let shape = npy.shape().to_vec();
    let (rows, cols) = match shape[..] {
        [r, c] => (r as usize, c as usize),
        _ => {
            return Err(format_err(
                path,
                format!("expected a 2-D array, found shape {shape:?}"),
            ));
        }
    };
    let order = npy.order();
    let dtype = npy.dtype();
    let float_size = match &dtype {
        npyz::DType::Plain(ts) if ts.type_char() == npyz::TypeChar::Float => Some(ts.size_field()),
        _ => None,
    };
    let flat: Vec<f64> = match float_size {
        Some(8) => npy
            .into_vec::<f64>()
            .map_err(|e| format_err(path, e.to_string()))?,
        Some(4) => npy
            .into_vec::<f32>()
            .map_err(|e| format_err(path, e.to_string()))?
            .into_iter()
            .map(f64::from)
            .collect(),
        _ => {
            return Err(format_err(
                path,
                format!(
                    "unsupported dtype {}; save the array as float64 or float32",
                    dtype.descr()
                ),
            ));
        }
    };
    if flat.len() != rows * cols {
        return Err(format_err(
            path,
            "data length does not match the header's shape",
        ));
    }
    let data = match order {
        npyz::Order::C => flat,
        npyz::Order::Fortran => {
            let mut d = vec![0.0; rows * cols];
            for r in 0..rows {
                for c in 0..cols {
                    d[r * cols + c] = flat[r + c * rows];
                }
            }
            d
        }
    };
    Ok(Array2 { rows, cols, data })
}

/// Reads a PNG as a field in [0, 1]: gray levels divided by the maximum level, colour by luma
/// (0.299 R + 0.587 G + 0.114 B), alpha ignored. The image's top row becomes the map's northmost
/// (last) row, so the picture keeps north up.
pub fn read_png_field(path: &Path) -> Result<Array2, IoError> {
    let file = File::open(path).map_err(|e| io_err(path, e))?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder
        .read_info()
        .map_err(|e| format_err(path, format!("not a readable PNG ({e})")))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| format_err(path, "PNG too large"))?;
    let mut buf = vec![0; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format_err(path, format!("cannot decode PNG ({e})")))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let channels = info.color_type.samples();
    let sixteen = info.bit_depth == png::BitDepth::Sixteen;
    let bytes_per_sample = if sixteen { 2 } else { 1 };
    let max = if sixteen { 65535.0 } else { 255.0 };
    let sample = |px: usize, ch: usize| -> f64 {
        let i = (px * channels + ch) * bytes_per_sample;
        if sixteen {
            f64::from(u16::from_be_bytes([buf[i], buf[i + 1]]))
        } else {
            f64::from(buf[i])
        }
    };
    let mut data = vec![0.0; w * h];
    for img_row in 0..h {
        let map_row = h - 1 - img_row;
        for col in 0..w {
            let px = img_row * w + col;
            let v = match channels {
                1 | 2 => sample(px, 0),
                _ => 0.299 * sample(px, 0) + 0.587 * sample(px, 1) + 0.114 * sample(px, 2),
            };
            data[map_row * w + col] = v / max;
        }
    }
    Ok(Array2 {
        rows: h,
        cols: w,
        data,
    })
}

/// Checks an array against the expected shape and for non-finite values.
pub fn check_field(path: &Path, a: &Array2, rows: usize, cols: usize) -> Result<(), IoError> {
    if a.rows != rows || a.cols != cols {
        return Err(IoError::Shape {
            path: path.to_path_buf(),
            expected_rows: rows,
            expected_cols: cols,
            found: format!("{} x {}", a.rows, a.cols),
        });
    }
    if let Some((i, &v)) = a.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(IoError::NonFinite {
            path: path.to_path_buf(),
            row: i / cols,
            col: i % cols,
            value: v,
        });
    }
    Ok(())
}

/// One capture of a user's flight plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Line of the file it came from (1-based), for error messages.
    pub line: usize,
    /// Capture time; None when the file has no `t_s` column.
    pub t_s: Option<f64>,
    pub x_m: f64,
    pub y_m: f64,
    pub altitude_m: f64,
}

/// Reads a poses CSV: a header naming the columns `x`, `y`, `altitude` (any order) and optionally
/// `t_s`, then one capture per line. Blank lines and lines starting with `#` are skipped.
pub fn read_poses(path: &Path) -> Result<Vec<Pose>, IoError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    parse_poses(&text, path)
}

pub fn parse_poses(text: &str, path: &Path) -> Result<Vec<Pose>, IoError> {
    // Spreadsheets save CSV with a byte-order mark; it is not part of the first column's name.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((header_index, header)) = lines.next() else {
        return Err(format_err(
            path,
            "empty file: expected a header `x,y,altitude`",
        ));
    };
    let header_line = header_index + 1;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let find = |name: &str| names.iter().position(|n| *n == name);
    for (i, n) in names.iter().enumerate() {
        if !["x", "y", "altitude", "t_s"].contains(n) {
            return Err(format_err(
                path,
                format!(
                    "line {header_line}: unknown column `{n}` (expected x, y, altitude and optionally t_s)"
                ),
            ));
        }
        if names[..i].contains(n) {
            return Err(format_err(
                path,
                format!("line {header_line}: column `{n}` appears twice in header `{header}`"),
            ));
        }
    }
    let col = |name: &str| {
        find(name).ok_or_else(|| {
            format_err(
                path,
                format!("line {header_line}: missing column `{name}` in header `{header}`"),
            )
        })
    };
    let (ix, iy, ia) = (col("x")?, col("y")?, col("altitude")?);
    let it = find("t_s");
    let mut poses = Vec::new();
    for (lineno, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != names.len() {
            return Err(format_err(
                path,
                format!(
                    "line {}: expected {} fields, found {}",
                    lineno + 1,
                    names.len(),
                    fields.len()
                ),
            ));
        }
        let num = |i: usize| -> Result<f64, IoError> {
            let s = fields[i];
            let v: f64 = s.parse().map_err(|_| {
                format_err(
                    path,
                    format!(
                        "line {}: column `{}` = `{s}` is not a number",
                        lineno + 1,
                        names[i]
                    ),
                )
            })?;
            if !v.is_finite() {
                return Err(format_err(
                    path,
                    format!(
                        "line {}: column `{}` = {v} is not finite",
                        lineno + 1,
                        names[i]
                    ),
                ));
            }
            Ok(v)
        };
        let pose = Pose {
            line: lineno + 1,
            t_s: it.map(num).transpose()?,
            x_m: num(ix)?,
            y_m: num(iy)?,
            altitude_m: num(ia)?,
        };
        if let (Some(t), Some(prev)) = (pose.t_s, poses.last().and_then(|p: &Pose| p.t_s))
            && t < prev
        {
            return Err(format_err(
                path,
                format!(
                    "line {}: t_s = {t} goes back in time (previous {prev})",
                    lineno + 1
                ),
            ));
        }
        poses.push(pose);
    }
    if poses.is_empty() {
        return Err(format_err(path, "no poses after the header"));
    }
    Ok(poses)
}

/// Writes text to a file, naming the file on failure.
pub fn write_text(path: &Path, text: &str) -> Result<(), IoError> {
    let mut f = BufWriter::new(File::create(path).map_err(|e| io_err(path, e))?);
    f.write_all(text.as_bytes()).map_err(|e| io_err(path, e))?;
    f.flush().map_err(|e| io_err(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("terrain-io-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn npy_round_trip() {
        let d = tmp("npy");
        let p = d.join("a.npy");
        let data: Vec<f64> = (0..12).map(|i| i as f64 * 0.5).collect();
        write_npy(&p, 3, 4, &data).unwrap();
        let a = read_npy(&p).unwrap();
        assert_eq!((a.rows, a.cols), (3, 4));
        assert_eq!(a.data, data);
        std::fs::remove_dir_all(d).unwrap();
    }

    #[test]
    fn npy_garbage_is_a_format_error() {
        let d = tmp("bad");
        let p = d.join("bad.npy");
        std::fs::write(&p, b"not numpy").unwrap();
        assert!(matches!(read_npy(&p), Err(IoError::Format { .. })));
        std::fs::remove_dir_all(d).unwrap();
    }

    #[test]
    fn png_is_read_north_up() {
        let d = tmp("png");
        let p = d.join("f.png");
        // 2 x 3 image: top row white, bottom row black.
        let pixels = [255u8, 255, 255, 0, 0, 0];
        {
            let f = File::create(&p).unwrap();
            let mut enc = png::Encoder::new(BufWriter::new(f), 3, 2);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header()
                .unwrap()
                .write_image_data(&pixels)
                .unwrap();
        }
        let a = read_png_field(&p).unwrap();
        assert_eq!((a.rows, a.cols), (2, 3));
        // Map row 1 (north) is the image's top row.
        assert_eq!(a.data, vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        std::fs::remove_dir_all(d).unwrap();
    }

    #[test]
    fn poses_parse_and_errors_name_the_line() {
        let p = Path::new("p.csv");
        let ok = parse_poses("x,y,altitude\n1,2,3\n\n# c\n4,5,6\n", p).unwrap();
        assert_eq!(ok.len(), 2);
        assert_eq!(ok[1].altitude_m, 6.0);
        let e = parse_poses("x,altitude\n1,2\n", p).unwrap_err().to_string();
        assert!(e.contains("missing column `y`"), "{e}");
        let e = parse_poses("x,y,altitude\n1,NaN,3\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2") && e.contains("`y` = NaN"), "{e}");
        let e = parse_poses("x,y,altitude\n1,2\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 2: expected 3 fields"), "{e}");
        let e = parse_poses("x,y,z\n", p).unwrap_err().to_string();
        assert!(e.contains("unknown column `z`"), "{e}");
        let t = parse_poses("t_s,x,y,altitude\n0,1,2,3\n5,1,2,3\n", p).unwrap();
        assert_eq!(t[1].t_s, Some(5.0));
        let e = parse_poses("t_s,x,y,altitude\n5,1,2,3\n1,1,2,3\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("back in time"), "{e}");
    }
}
