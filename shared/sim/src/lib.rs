//! The simulated world of terrain-ipp: ground-truth fields (generated, or loaded from `.npy` and
//! PNG files) and the simulated camera that measures them.

pub mod camera;
pub mod ground_truth;
pub mod io;
