//! The planning core of terrain-ipp (Section V of Popovic et al., IROS 2017): polynomial
//! trajectories, the informative objective, the lattice and its greedy search, the
//! coverage baseline, and one replan combining them with an optimiser of `terrain-optim`.

pub mod coverage;
pub mod lattice;
pub mod objective;
pub mod planner;
pub mod rigtree;
pub mod trajectory;
