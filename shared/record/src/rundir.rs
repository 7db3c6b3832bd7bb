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

/// `.<name>.<tag>` beside `target`: where what belongs to a run directory is written before
/// the run is whole (its staging folder, a mission's logs).
pub fn hidden_sibling(target: &Path, tag: &str) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let parent = target
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    parent.join(format!(".{name}.{tag}"))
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
        Self::create_keyed(target, &std::process::id().to_string(), false)
    }

    /// Like [`RunDir::create`], with a staging folder named by `key` instead of the process:
    /// `resume` keeps what an earlier process with the same key staged (a restarted recorder
    /// carries on with the measurement rows it wrote), otherwise it starts empty.
    pub fn create_keyed(target: &Path, key: &str, resume: bool) -> Result<Self, RunDirError> {
        if target.exists() {
            let empty = std::fs::read_dir(target)
                .map(|mut d| d.next().is_none())
                .unwrap_or(false);
            if !empty && !target.join("summary.json").exists() {
                return Err(RunDirError::NotARunDir(target.to_path_buf()));
            }
        }
        let staging = hidden_sibling(target, &format!("partial-{key}"));
        let parent = staging.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| IoError::Io {
            path: parent.to_path_buf(),
            reason: e.to_string(),
        })?;
        if staging.exists() && !resume {
            let _ = std::fs::remove_dir_all(&staging);
        }
        if !staging.is_dir() {
            std::fs::create_dir(&staging).map_err(|e| IoError::Io {
                path: staging.clone(),
                reason: e.to_string(),
            })?;
        }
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

    /// The final map: `map_mean.npy`, `map_var.npy` (rows x cols), and its covariance: dense as
    /// `map_cov.npy` (n x n); tiled as `map_cov_blocks.npy` (k x tile² x tile²) with
    /// `map_cov_index.npy` (one row per kept tile pair: tile row, tile col, offset rows, offset
    /// cols, block).
    pub fn write_map(&self, map: &mut terrain_mapping::FieldMap) -> Result<(), IoError> {
        let g = map.grid();
        self.write_npy("map_mean.npy", g.rows, g.cols, map.mean())?;
        self.write_npy("map_var.npy", g.rows, g.cols, &map.variances())?;
        match map {
            terrain_mapping::FieldMap::Dense(m) => {
                let n = g.cells();
                self.write_npy("map_cov.npy", n, n, m.covariance())
            }
            terrain_mapping::FieldMap::Tiled(m) => {
                let index = m.export_index();
                let cpt = index.tile * index.tile;
                let pairs = index.pairs.iter().flatten().copied();
                io::write_array(
                    &self.file("map_cov_index.npy"),
                    &[index.pairs.len(), 5],
                    pairs,
                )?;
                io::write_array(
                    &self.file("map_cov_blocks.npy"),
                    &[index.blocks, cpt, cpt],
                    m.export_blocks().flatten().copied(),
                )
            }
        }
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

    /// Flushes every staged file and the staging folder to disk, so the run survives a power
    /// cut once [`RunDir::finish`] has renamed it (`pipeline.fsync`).
    pub fn sync(&self) -> Result<(), IoError> {
        let err = |p: &Path, e: std::io::Error| IoError::Io {
            path: p.to_path_buf(),
            reason: e.to_string(),
        };
        let entries = std::fs::read_dir(&self.staging).map_err(|e| err(&self.staging, e))?;
        for e in entries.flatten() {
            let path = e.path();
            if path.is_file() {
                std::fs::File::open(&path)
                    .and_then(|f| f.sync_all())
                    .map_err(|e| err(&path, e))?;
            }
        }
        let parent = self.staging.parent().unwrap_or(Path::new("."));
        for dir in [&self.staging, parent] {
            std::fs::File::open(dir)
                .and_then(|f| f.sync_all())
                .map_err(|e| err(dir, e))?;
        }
        Ok(())
    }

    /// Abandons the run, removing what was written.
    pub fn discard(self) {
        let _ = std::fs::remove_dir_all(&self.staging);
    }
}

/// What a run logs frame by frame: the measurement rows, the metrics and capture positions.
#[derive(Debug, Clone, Default)]
pub struct RunLog {
    /// The body of `measurements.csv`; None when its rows went straight into the run's file as
    /// the frames arrived (the pipeline's recorder, whose missions can last hours).
    measurements_csv: Option<String>,
    /// Rows of `measurements.csv`.
    pub measurement_rows: usize,
    /// (t_s, x, y, altitude) of each fused capture.
    pub captures: Vec<(f64, f64, f64, f64)>,
    /// Metrics after each fused frame, with its time.
    pub metrics: Vec<(f64, MapMetrics)>,
}

/// The rows of `measurements.csv` for one frame (no header).
pub fn measurement_rows(
    frame: u64,
    t_s: f64,
    pose: (f64, f64, f64),
    batch: &[Measurement],
) -> String {
    let (x, y, h) = pose;
    // `{}` prints the shortest string that parses back to the same f64: lossless.
    let mut prefix = vec![frame.to_string()];
    prefix.extend([t_s, x, y, h].map(|v| v.to_string()));
    csv_rows(batch.iter().map(|meas| {
        let b = meas.block;
        let block = [b.row, b.col, b.rows, b.cols].map(|v| v.to_string());
        let values = [meas.value, meas.variance].map(|v| v.to_string());
        prefix.iter().cloned().chain(block).chain(values).collect()
    }))
}

/// One frame of a recorded `measurements.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    pub frame: u64,
    pub t_s: f64,
    pub pose: (f64, f64, f64),
    pub batch: Vec<Measurement>,
}

/// Reads a run's `measurements.csv` back into frames, in file order (frames with no
/// measurement have no rows, so they are not there). Every error names the file and line.
pub fn read_measurements(path: &Path) -> Result<Vec<RecordedFrame>, IoError> {
    let reader = csv::Reader::from_path(path).map_err(|e| IoError::Io {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    parse_measurements(reader, path)
}

/// [`read_measurements`] of rows held in memory (header first); `path` names them in errors.
pub fn read_measurements_from(bytes: &[u8], path: &Path) -> Result<Vec<RecordedFrame>, IoError> {
    parse_measurements(csv::Reader::from_reader(bytes), path)
}

fn parse_measurements<R: std::io::Read>(
    mut reader: csv::Reader<R>,
    path: &Path,
) -> Result<Vec<RecordedFrame>, IoError> {
    let bad = |line: u64, reason: String| IoError::Format {
        path: path.to_path_buf(),
        reason: format!("line {line}: {reason}"),
    };
    let header = reader
        .headers()
        .map_err(|e| bad(1, e.to_string()))?
        .iter()
        .collect::<Vec<_>>()
        .join(",");
    if header != MEASUREMENTS_HEADER {
        return Err(bad(
            1,
            format!("header `{header}`, expected `{MEASUREMENTS_HEADER}`"),
        ));
    }
    let names: Vec<&str> = MEASUREMENTS_HEADER.split(',').collect();
    let mut frames: Vec<RecordedFrame> = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| bad(0, e.to_string()))?;
        let line = record.position().map_or(0, |p| p.line());
        let number = |i: usize| -> Result<f64, IoError> {
            let text = &record[i];
            let v: f64 = text
                .parse()
                .map_err(|_| bad(line, format!("{} = `{text}`: not a number", names[i])))?;
            if !v.is_finite() {
                return Err(bad(line, format!("{} = {v}: not finite", names[i])));
            }
            Ok(v)
        };
        let count = |i: usize| -> Result<usize, IoError> {
            let text = &record[i];
            text.parse()
                .map_err(|_| bad(line, format!("{} = `{text}`: not a count", names[i])))
        };
        let frame = count(0)? as u64;
        let measurement = Measurement {
            block: terrain_mapping::Block {
                row: count(5)?,
                col: count(6)?,
                rows: count(7)?,
                cols: count(8)?,
            },
            value: number(9)?,
            variance: number(10)?,
        };
        match frames.last_mut() {
            Some(f) if f.frame == frame => f.batch.push(measurement),
            _ => frames.push(RecordedFrame {
                frame,
                t_s: number(1)?,
                pose: (number(2)?, number(3)?, number(4)?),
                batch: vec![measurement],
            }),
        }
    }
    Ok(frames)
}

impl RunLog {
    /// A log that keeps `measurements.csv` in memory.
    pub fn new() -> Self {
        Self {
            measurements_csv: Some(format!("{MEASUREMENTS_HEADER}\n")),
            ..Self::default()
        }
    }

    /// A log whose measurement rows are written to the run's `measurements.csv` by the caller.
    pub fn streamed() -> Self {
        Self::default()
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
        if let Some(text) = &mut self.measurements_csv {
            text.push_str(&measurement_rows(frame, t_s, pose, batch));
        }
        self.frame_streamed(t_s, pose, batch.len(), m);
    }

    /// Logs one fused frame whose `rows` measurement rows are in the run's file already.
    pub fn frame_streamed(&mut self, t_s: f64, pose: (f64, f64, f64), rows: usize, m: MapMetrics) {
        let (x, y, h) = pose;
        self.measurement_rows += rows;
        self.captures.push((t_s, x, y, h));
        self.metrics.push((t_s, m));
    }

    /// The text of `metrics.csv`.
    pub fn metrics_csv(&self) -> String {
        let mut text = format!("{METRICS_HEADER}\n");
        text.push_str(&csv_rows(self.metrics.iter().map(|(t_s, m)| {
            [
                t_s,
                &m.trace,
                &m.trace_interesting,
                &m.rmse,
                &m.wrmse,
                &m.mll,
                &m.wmll,
            ]
            .map(|v| v.to_string())
            .to_vec()
        })));
        text
    }

    /// Writes `measurements.csv` (unless it was streamed there, which is then checked) and
    /// `metrics.csv`.
    pub fn write_csvs(&self, run: &RunDir) -> Result<(), IoError> {
        match &self.measurements_csv {
            Some(text) => run.write_text("measurements.csv", text)?,
            None => {
                let path = run.file("measurements.csv");
                if !path.is_file() {
                    return Err(IoError::Io {
                        path,
                        reason: "the streamed measurement rows are missing".into(),
                    });
                }
            }
        }
        run.write_text("metrics.csv", &self.metrics_csv())
    }
}

/// CSV rows (no header) as text.
fn csv_rows(rows: impl IntoIterator<Item = Vec<String>>) -> String {
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(Vec::new());
    for row in rows {
        // Writing to memory cannot fail.
        let _ = w.write_record(&row);
    }
    w.into_inner()
        .map(|bytes| String::from_utf8_lossy(&bytes).into_owned())
        .unwrap_or_default()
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
