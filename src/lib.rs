//! The front end's library: the in-process mission (`sim`), the benchmark (`bench`) and the
//! survey of a user's own poses (`survey`). They sit with the front end because they drive the
//! libraries end to end (policy, simulated world, record) and nothing else calls them.

pub mod bench;
pub mod imagery;
pub mod replay;
pub mod sim;
pub mod survey;

use std::path::PathBuf;
use terrain_mapping::{FusionError, PriorError};

/// Why a `sim` or `survey` run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Io(#[from] terrain_sim::io::IoError),
    #[error(transparent)]
    RunDir(#[from] terrain_record::RunDirError),
    #[error(transparent)]
    Record(#[from] terrain_record::RecordError),
    #[error("figure: {0}")]
    Figure(#[from] terrain_record::figures::FigureError),
    #[error("GP prior: {0}")]
    Prior(#[from] PriorError),
    #[error(transparent)]
    Step(#[from] terrain_mission::StepError),
    #[error("capture at t = {t_s} s: {source}")]
    Fusion { t_s: f64, source: FusionError },
    #[error("capture {frame}: {source}")]
    SurveyFusion { frame: usize, source: FusionError },
    #[error("capture {frame}: its image was refused")]
    ImageFrame { frame: usize },
    #[error("{path} line {line}: {field} = {value} is outside the flight bounds [{lo}, {hi}]")]
    PoseOutOfBounds {
        path: PathBuf,
        line: usize,
        field: &'static str,
        value: f64,
        lo: f64,
        hi: f64,
    },
    #[error("summary.json: {0}")]
    Summary(#[from] serde_json::Error),
}

#[cfg(test)]
mod report_tests;
