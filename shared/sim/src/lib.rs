//! Simulation side of terrain-ipp: ground-truth fields, the simulated camera, run directories,
//! figures, the in-process missions and the benchmark.

pub mod bench;
pub mod camera;
pub mod figures;
pub mod ground_truth;
pub mod io;
pub mod mission;
pub mod report;
pub mod rundir;
pub mod survey;
