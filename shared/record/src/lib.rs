//! The record of a run: the run directory (written in a staging folder and renamed into place),
//! its file formats, the mission record both the in-process mission and the recorder process
//! fill, the report and the figures.
//!
//! # The plan files of a mission
//!
//! `plans.csv` has one row per flown (or refused) plan and only scalar columns:
//!
//! | column | meaning |
//! |---|---|
//! | `plan` | plan index, from 0 |
//! | `t_start_s` | mission time at which the plan starts |
//! | `duration_s` | the flown trajectory's duration (after `time_scale`) |
//! | `flown_s` | how long it was flown (less than `duration_s` when the budget cut it) |
//! | `objective`, `lattice_objective`, `gain` | the flown plan's objective, the lattice search's, and the information gain (NaN where a planner has none) |
//! | `measurements` | captures taken along the plan |
//! | `evaluations`, `lattice_evaluations` | objective evaluations of the optimiser (or RIG-tree) and of the lattice search |
//! | `precompute_s`, `lattice_s`, `optimise_s` | wall times of the replan's stages |
//! | `fallback` | why the planner fell back, if it did (empty otherwise) |
//! | `time_scale` | the factor the segment times were multiplied by to stay within the vehicle's speed and acceleration limits (1 when flown as planned) |
//! | `refused` | `true` when the plan leaves the flight bounds and was not flown (`flown_s` 0, `t_start_s` when it was refused) |
//!
//! `plan_points.csv` holds the plans' lists in long form, one row per element:
//! `plan,list,index,x_m,y_m,altitude_m,value_s`. `list` is `waypoints` or `lattice_waypoints`
//! (a point: `x_m`, `y_m`, `altitude_m` filled, `value_s` empty) or `segment_durations_s` or
//! `measurement_times_s` (a time: `value_s` filled, the coordinates empty); `index` counts from
//! 0 within each plan's list.
//!
//! `tracking.csv` (when the executor sent tracking samples) has one row per setpoint:
//! `t_s,plan,planned_x_m,planned_y_m,planned_altitude_m,reported_x_m,reported_y_m,reported_altitude_m,error_m`,
//! the error being the distance between the two positions; `tracking.png` draws it.
//!
//! Figures are PNG; line plots (and grids of them) also get an SVG twin of the same name.

pub mod executor;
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

pub use executor::{ExecutorRecord, FlightReport, Pause};
pub use outcome::{
    EvolutionPicks, FrameEntry, FrameSnapshot, KeptSnapshot, MissionOutcome, MissionRecord,
    PlanRecord,
};
pub use rundir::{RunDir, RunDirError, RunLog};
pub use write::{RecordError, write_outcome};
