//! The record of a run: the run directory (written in a staging folder and renamed into place),
//! its file formats, the mission record both the in-process mission and the recorder process
//! fill, the report and the figures.

pub mod figures;
pub mod formats;
pub mod outcome;
pub mod poses;
pub mod report;
pub mod rundir;
pub mod summary;
#[doc(hidden)]
pub mod testing;
pub mod write;

pub use outcome::{FrameSnapshot, MissionOutcome, MissionRecord, PlanRecord};
pub use rundir::{RunDir, RunDirError, RunLog};
pub use write::{RecordError, write_outcome};
