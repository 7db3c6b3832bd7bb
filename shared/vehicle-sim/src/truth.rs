//! The truth log: the simulator's own state, one CSV row per physics step, flushed per row so a
//! test or a killed run reads every row written.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

pub const HEADER: &str =
    "unix_ns,time_boot_ms,x_m,y_m,altitude_m,vx_mps,vy_mps,vz_mps,mode,armed,setpoints";

/// One row, in map coordinates (x = East, y = North, altitude = -Down; velocities alike).
#[derive(Debug, Clone, PartialEq)]
pub struct Row<'a> {
    pub unix_ns: u128,
    pub time_boot_ms: u32,
    pub pos_map: [f64; 3],
    pub vel_map: [f64; 3],
    pub mode: &'a str,
    pub armed: bool,
    /// Setpoints accepted so far: when the stream stopped, to the step.
    pub setpoints: u64,
}

#[derive(Debug, thiserror::Error)]
#[error("truth log {}: {source}", path.display())]
pub struct TruthError {
    pub path: PathBuf,
    pub source: std::io::Error,
}

pub struct TruthLog {
    path: PathBuf,
    out: BufWriter<File>,
}

impl TruthLog {
    pub fn create(path: &Path) -> Result<Self, TruthError> {
        let err = |source| TruthError {
            path: path.to_path_buf(),
            source,
        };
        let mut out = BufWriter::new(File::create(path).map_err(err)?);
        writeln!(out, "{HEADER}")
            .and_then(|_| out.flush())
            .map_err(err)?;
        Ok(Self {
            path: path.to_path_buf(),
            out,
        })
    }

    pub fn write(&mut self, r: &Row<'_>) -> Result<(), TruthError> {
        // `+ 0.0` turns -0.0 into 0.0, which reads better in a CSV.
        let [x, y, a] = r.pos_map.map(|v| v + 0.0);
        let [vx, vy, vz] = r.vel_map.map(|v| v + 0.0);
        writeln!(
            self.out,
            "{},{},{x:.4},{y:.4},{a:.4},{vx:.4},{vy:.4},{vz:.4},{},{},{}",
            r.unix_ns,
            r.time_boot_ms,
            r.mode,
            u8::from(r.armed),
            r.setpoints
        )
        .and_then(|_| self.out.flush())
        .map_err(|source| TruthError {
            path: self.path.clone(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_readable_while_the_log_is_open() {
        let dir = std::env::temp_dir().join(format!("vsim-truth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("truth.csv");
        let mut log = TruthLog::create(&path).unwrap();
        log.write(&Row {
            unix_ns: 1_700_000_000_000_000_000,
            time_boot_ms: 1234,
            pos_map: [1.0, -2.5, 5.0],
            vel_map: [0.25, -0.0, -1.0],
            mode: "OFFBOARD",
            armed: true,
            setpoints: 3,
        })
        .unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text,
            format!(
                "{HEADER}\n1700000000000000000,1234,1.0000,-2.5000,5.0000,0.2500,0.0000,-1.0000,OFFBOARD,1,3\n"
            )
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_unwritable_path_names_the_file() {
        let e = TruthLog::create(Path::new("/nonexistent-dir/truth.csv"))
            .err()
            .unwrap();
        assert!(e.to_string().contains("/nonexistent-dir/truth.csv"), "{e}");
    }
}
