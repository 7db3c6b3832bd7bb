//! The optimisers of terrain-ipp, each over a box: CMA-ES (the planner's default), a
//! primal-dual interior-point method, Bayesian optimisation, and the small projected BFGS of the
//! GP hyperparameter fit. They share one [`BoxProblem`] (start point and bounds, checked once)
//! and one [`OptimError`].

pub mod bayes_opt;
pub mod box_bfgs;
pub mod cmaes;
pub mod interior_point;
pub mod parallel;
mod problem;

pub use problem::{BestPoint, BoundsRule, BoxProblem, OptimError, setting};
