//! The planning core of terrain-ipp (Section V of Popovic et al., IROS 2017): polynomial
//! trajectories, the informative objective, the lattice and its greedy search, CMA-ES, the
//! coverage baseline, and one replan combining them.

pub mod bayes_opt;
pub mod cmaes;
pub mod coverage;
pub mod interior_point;
pub mod lattice;
pub mod objective;
pub mod parallel;
pub mod planner;
pub mod rigtree;
pub mod trajectory;
