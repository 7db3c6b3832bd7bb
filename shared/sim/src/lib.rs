//! Simulation side of terrain-ipp: ground-truth fields, the simulated camera, run directories,
//! figures and the in-process missions.

pub mod camera;
pub mod figures;
pub mod ground_truth;
pub mod io;
pub mod mission;
pub mod report;
pub mod rundir;
pub mod survey;
