//! The run directory every `survey`, `sim` and `mission` writes (see docs/ARCHITECTURE.md).
//!
//! Files are written into a hidden sibling folder and renamed into place at the end, so a run
//! that fails half-way never leaves a half-written directory behind.

use crate::formats as io;
use std::path::{Path, PathBuf};
use terrain_mapping::Measurement;
use terrain_mapping::metrics::MapMetrics;
use terrain_sim::io::IoError;

pub const MEASUREMENTS_HEADER: &str =
    "frame,t_s,x_m,y_m,altitude_m,row,col,block_rows,block_cols,value,variance";
pub const METRICS_HEADER: &str = "t_s,trace,trace_interesting,rmse,wrmse,mll,wmll";

#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    #[error(
        "output folder {0} exists and is not a previous run (no summary.json); choose another --out or remove it"
    )]
    NotARunDir(PathBuf),
    #[error(transparent)]
    Io(#[from] IoError),
}

/// A run directory being written.
#[derive(Debug)]
pub struct RunDir {
    target: PathBuf,
    staging: PathBuf,
}

impl RunDir {
    /// Starts a run directory at `target`. An existing previous run there (it has a summary.json)
    /// is replaced when the new one finishes; any other non-empty folder is refused.
    pub fn create(target: &Path) -> Result<Self, RunDirError> {
        if target.exists() {
            let empty = std::fs::read_dir(target)
                .map(|mut d| d.next().is_none())
                .unwrap_or(false);
            if !empty && !target.join("summary.json").exists() {
                return Err(RunDirError::NotARunDir(target.to_path_buf()));
            }
        }
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "run".into());
        let parent = target
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| IoError::Io {
            path: parent.to_path_buf(),
            reason: e.to_string(),
        })?;
        let staging = parent.join(format!(".{name}.partial-{}", std::process::id()));
        if staging.exists() {
            let _ = std::fs::remove_dir_all(&staging);
        }
        std::fs::create_dir(&staging).map_err(|e| IoError::Io {
            path: staging.clone(),
            reason: e.to_string(),
        })?;
        Ok(Self {
            target: target.to_path_buf(),
            staging,
        })
    }

    /// Where a file of this run is being written.
    pub fn file(&self, name: &str) -> PathBuf {
        self.staging.join(name)
    }

    pub fn write_text(&self, name: &str, text: &str) -> Result<(), IoError> {
        io::write_text(&self.file(name), text)
    }

    pub fn write_npy(
        &self,
        name: &str,
        rows: usize,
        cols: usize,
        data: &[f64],
    ) -> Result<(), IoError> {
        io::write_npy(&self.file(name), rows, cols, data)
    }

    /// Moves the finished run into place and returns its path.
    pub fn finish(self) -> Result<PathBuf, IoError> {
        let err = |p: &Path, e: std::io::Error| IoError::Io {
            path: p.to_path_buf(),
            reason: e.to_string(),
        };
        if self.target.exists() {
            std::fs::remove_dir_all(&self.target).map_err(|e| err(&self.target, e))?;
        }
        std::fs::rename(&self.staging, &self.target).map_err(|e| err(&self.target, e))?;
        Ok(self.target.clone())
    }

    /// Abandons the run, removing what was written.
    pub fn discard(self) {
        let _ = std::fs::remove_dir_all(&self.staging);
    }
}

/// What a run logs frame by frame: the CSV bodies and capture positions.
#[derive(Debug, Clone, Default)]
pub struct RunLog {
    pub measurements_csv: String,
    pub metrics_csv: String,
    /// (t_s, x, y, altitude) of each fused capture.
    pub captures: Vec<(f64, f64, f64, f64)>,
    /// Metrics after each fused frame, with its time.
    pub metrics: Vec<(f64, MapMetrics)>,
}

impl RunLog {
    pub fn new() -> Self {
        Self {
            measurements_csv: format!("{MEASUREMENTS_HEADER}\n"),
            metrics_csv: format!("{METRICS_HEADER}\n"),
            ..Self::default()
        }
    }

    /// Logs one fused frame.
    pub fn frame(
        &mut self,
        frame: u64,
        t_s: f64,
        pose: (f64, f64, f64),
        batch: &[Measurement],
        m: MapMetrics,
    ) {
        let (x, y, h) = pose;
        // `{}` prints the shortest string that parses back to the same f64: lossless.
        let mut prefix = vec![frame.to_string()];
        prefix.extend([t_s, x, y, h].map(|v| v.to_string()));
        append_rows(
            &mut self.measurements_csv,
            batch.iter().map(|meas| {
                let b = meas.block;
                let block = [b.row, b.col, b.rows, b.cols].map(|v| v.to_string());
                let values = [meas.value, meas.variance].map(|v| v.to_string());
                prefix.iter().cloned().chain(block).chain(values).collect()
            }),
        );
        let metrics = [
            t_s,
            m.trace,
            m.trace_interesting,
            m.rmse,
            m.wrmse,
            m.mll,
            m.wmll,
        ];
        append_rows(
            &mut self.metrics_csv,
            [metrics.map(|v| v.to_string()).to_vec()],
        );
        self.captures.push((t_s, x, y, h));
        self.metrics.push((t_s, m));
    }
}

/// Appends CSV rows (no header) to `text`.
fn append_rows(text: &mut String, rows: impl IntoIterator<Item = Vec<String>>) {
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(Vec::new());
    for row in rows {
        // Writing to memory cannot fail.
        let _ = w.write_record(&row);
    }
    if let Ok(bytes) = w.into_inner() {
        text.push_str(&String::from_utf8_lossy(&bytes));
    }
}

/// One row of `metrics.csv`.
#[derive(Debug, Clone, Copy, serde::Deserialize)]
struct MetricsRow {
    t_s: f64,
    trace: f64,
    trace_interesting: f64,
    rmse: f64,
    wrmse: f64,
    mll: f64,
    wmll: f64,
}

/// Why a run's `metrics.csv` could not be read.
#[derive(Debug, thiserror::Error)]
pub enum MetricsCsvError {
    #[error("expected the header `{METRICS_HEADER}`")]
    Header,
    #[error("{0}")]
    Csv(#[from] csv::Error),
}

/// Reads a `metrics.csv` back: (time, metrics after that frame).
pub fn read_metrics_csv(text: &str) -> Result<Vec<(f64, MapMetrics)>, MetricsCsvError> {
    let mut reader = csv::Reader::from_reader(text.as_bytes());
    let header: Vec<String> = reader.headers()?.iter().map(str::to_string).collect();
    if header.join(",") != METRICS_HEADER {
        return Err(MetricsCsvError::Header);
    }
    let mut curve = Vec::new();
    for row in reader.deserialize::<MetricsRow>() {
        let r = row?;
        curve.push((
            r.t_s,
            MapMetrics {
                trace: r.trace,
                trace_interesting: r.trace_interesting,
                rmse: r.rmse,
                wrmse: r.wrmse,
                mll: r.mll,
                wmll: r.wmll,
            },
        ));
    }
    Ok(curve)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_a_foreign_folder_and_replaces_a_run() {
        let base = std::env::temp_dir().join(format!("terrain-rundir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        std::fs::create_dir_all(base.join("foreign")).unwrap();
        std::fs::write(base.join("foreign/keep.txt"), "mine").unwrap();
        assert!(matches!(
            RunDir::create(&base.join("foreign")),
            Err(RunDirError::NotARunDir(_))
        ));
        assert!(base.join("foreign/keep.txt").exists());

        let run = RunDir::create(&base.join("run")).unwrap();
        run.write_text("summary.json", "{}").unwrap();
        assert!(!base.join("run").exists(), "nothing visible before finish");
        run.finish().unwrap();
        let again = RunDir::create(&base.join("run")).unwrap();
        again.write_text("summary.json", "{\"v\":2}").unwrap();
        again.finish().unwrap();
        assert_eq!(
            std::fs::read_to_string(base.join("run/summary.json")).unwrap(),
            "{\"v\":2}"
        );
        std::fs::remove_dir_all(&base).unwrap();
    }
}
