//! Loading ground-truth fields: `.npy` arrays and grayscale PNG images. Every error names the
//! file and what was wrong with it.

use std::fs::File;
use std::io::{BufReader, Read};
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::BufWriter;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("terrain-io-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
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
}
