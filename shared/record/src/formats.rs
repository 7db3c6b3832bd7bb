//! Writing the run directory's files: `.npy` arrays and text. Every error names the file.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use terrain_sim::io::IoError;

pub(crate) fn io_err(path: &Path, e: impl std::fmt::Display) -> IoError {
    IoError::Io {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Writes a row-major rows x cols f64 array as a C-order `.npy` file.
pub fn write_npy(path: &Path, rows: usize, cols: usize, data: &[f64]) -> Result<(), IoError> {
    assert_eq!(
        data.len(),
        rows * cols,
        "array length does not match its shape"
    );
    write_array(path, &[rows, cols], data.iter().copied())
}

/// Writes an array of any shape (C order) as .npy, streaming its elements; `data` must yield
/// exactly the shape's product of them.
pub fn write_array<T: npyz::AutoSerialize>(
    path: &Path,
    shape: &[usize],
    data: impl IntoIterator<Item = T>,
) -> Result<(), IoError> {
    let file = File::create(path).map_err(|e| io_err(path, e))?;
    use npyz::WriterBuilder;
    let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    let mut w = npyz::WriteOptions::<T>::new()
        .default_dtype()
        .shape(&shape)
        .writer(BufWriter::new(file))
        .begin_nd()
        .map_err(|e| io_err(path, e))?;
    w.extend(data).map_err(|e| io_err(path, e))?;
    w.finish().map_err(|e| io_err(path, e))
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

    use terrain_sim::io::read_npy;

    #[test]
    fn npy_round_trip() {
        let d = crate::testing::TempDir::new("npy");
        let p = d.file("a.npy");
        let data: Vec<f64> = (0..12).map(|i| i as f64 * 0.5).collect();
        write_npy(&p, 3, 4, &data).unwrap();
        let a = read_npy(&p).unwrap();
        assert_eq!((a.rows, a.cols), (3, 4));
        assert_eq!(a.data, data);
    }
}
