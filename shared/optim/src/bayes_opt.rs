//! Bayesian optimisation over a box with time-weighted expected improvement.
//!
//! The BO baseline of Popovic et al. (IROS 2017, Section VI-C) refines the lattice solution with a
//! Gaussian-process surrogate of the objective over the 12 waypoint coordinates, 60 evaluations,
//! the lattice solution as the first point, and the time-weighted expected improvement studied by
//! Gelbart, Snoek & Adams (UAI 2014): expected improvement divided by the predicted evaluation
//! time, so that equally promising but cheaper points are tried first. The authors used MATLAB;
//! this is a small implementation of the same scheme:
//!
//! 1. **Initial design**: `x0` (clamped into the box), then `initial_points` seeded Latin
//!    hypercube points.
//! 2. **Surrogate**: a zero-mean GP on coordinates normalised to `[0, 1]` and values
//!    standardised to zero mean and unit variance, with an ARD kernel (Matern 5/2 by default,
//!    or squared exponential), signal variance and noise variance. The `d + 2` log
//!    hyperparameters maximise the log marginal likelihood (Rasmussen & Williams 2006, Eq. 5.8)
//!    with its analytic gradient, by the box-bounded [`crate::interior_point`] method, refitted
//!    after every evaluation from the previous optimum and from a fixed default.
//! 3. **Cost model**: a second GP of the same kind on `ln(cost_s)` of the feasible
//!    evaluations; the predicted cost is `exp(mean)`, as in Gelbart et al. and MATLAB's
//!    `expected-improvement-per-second`.
//! 4. **Acquisition**: `ln EI(x) - mean_ln_cost(x)` (the log of EI per second), with EI
//!    computed in log space so that it stays informative where EI underflows. Maximised by
//!    seeded random multistart: `acquisition_samples` uniform points plus as many perturbations
//!    (standard deviation 0.05 of the box) of the three best evaluated points, then CMA-ES
//!    ([`crate::cmaes`]) from the `acquisition_starts` best of them.
//! 5. After the budget, the surrogate mean is minimised the same way (from the evaluated points
//!    and random samples) and reported next to the best evaluated point.
//!
//! # Choices
//!
//! * **Two results.** `best.x` is the best *evaluated* point: its value is known and finite if
//!   any evaluation was. `surrogate_x` minimises the final GP mean over the box, which is what
//!   the paper's BO returns ("the best point under the surrogate"); it is *not* evaluated, so it
//!   costs no budget, but it may be infeasible (the caller should evaluate it and fall back to
//!   `best.x` if it is worse or `+inf`). Its predicted mean is `surrogate_mean`.
//! * **Non-finite values** (the objective's `+inf` for rejected trajectories, also NaN and
//!   `-inf`) are recorded as `+inf`. For the surrogate they are replaced by the worst finite
//!   value seen so far, which steers the search away without breaking the GP; their costs are
//!   left out of the cost model (rejections are cheap and would lure the search into the
//!   infeasible region). While no value is finite the next point is drawn uniformly.
//! * **Timing.** [`minimize`] measures each evaluation with `std::time::Instant`, which makes a
//!   time-weighted run depend on the machine's timing. [`minimize_with_cost`] takes the cost
//!   from the objective (e.g. a deterministic proxy, or unit cost), and `time_weighted = false`
//!   uses plain EI: both make runs bit-for-bit reproducible for a seed.
//! * **Budget.** Exactly `max_evaluations` evaluations (validation enforces
//!   `initial_points < max_evaluations`). No evaluation is ever outside the closed box: points
//!   are chosen in `[0, 1]^d` and mapped back with clamping.
//! * **Model failure.** If no hyperparameters give a positive-definite covariance (not seen in
//!   practice: the noise variance is at least 1e-6 of the data variance), the next point is drawn
//!   uniformly; `model_failures` counts such iterations.

use std::time::Instant;

use crate::cmaes::{self, CmaesOptions};
use crate::interior_point::{self, InteriorPointOptions};
use crate::problem::{BestPoint, BoundsRule, BoxProblem, OptimError, setting};
use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Mat, Side};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Bounds of the log hyperparameters: length scales (in units of the box width), signal
/// variance and noise variance (in units of the data variance).
const LENGTH_SCALE_RANGE: (f64, f64) = (1e-2, 20.0);
const SIGNAL_VARIANCE_RANGE: (f64, f64) = (1e-2, 1e2);
const NOISE_VARIANCE_RANGE: (f64, f64) = (1e-6, 1.0);
/// Default start of the hyperparameter fit.
const DEFAULT_LENGTH_SCALE: f64 = 0.5;
const DEFAULT_NOISE_VARIANCE: f64 = 1e-3;
/// Relative KKT tolerance of the hyperparameter fit.
const HYPER_TOL: f64 = 1e-4;
/// Initial CMA-ES step of the acquisition refinement, in units of the box width.
const REFINE_SIGMA: f64 = 0.1;
/// Standard deviation of the local acquisition candidates, in units of the box width.
const LOCAL_SD: f64 = 0.05;
/// Number of evaluated points the local candidates are drawn around.
const LOCAL_CENTRES: usize = 3;
/// Terms of the continued fraction of the Mills ratio.
const MILLS_TERMS: usize = 100;
/// Smallest cost in seconds; smaller (or negative) reported costs are raised to it.
const MIN_COST_S: f64 = 1e-9;

/// The surrogate's covariance function (ARD, on normalised coordinates).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SurrogateKernel {
    /// Matern 5/2, the usual BO default (Snoek et al. 2012, MATLAB `bayesopt`).
    Matern52,
    SquaredExponential,
}

/// Options of a BO run. Build with [`BayesOptOptions::new`] and override fields with
/// struct-update syntax.
#[derive(Debug, Clone, PartialEq)]
pub struct BayesOptOptions {
    /// First point to evaluate (the lattice solution); clamped into the box.
    pub x0: Vec<f64>,
    /// Finite lower bounds.
    pub lower: Vec<f64>,
    /// Finite upper bounds.
    pub upper: Vec<f64>,
    /// Objective evaluations, `x0` and the initial design included. Default 60 (the paper).
    pub max_evaluations: usize,
    /// Latin hypercube points after `x0`; `1 + initial_points <= max_evaluations`. Default 4
    /// (MATLAB `bayesopt`'s `NumSeedPoints`).
    pub initial_points: usize,
    /// Seed of every random choice (initial design, candidates, CMA-ES).
    pub seed: u64,
    /// Divide EI by the predicted cost (Gelbart et al.). Default true.
    pub time_weighted: bool,
    /// Default [`SurrogateKernel::Matern52`].
    pub kernel: SurrogateKernel,
    /// Uniform random acquisition candidates per iteration (as many local ones are added).
    /// Default 1000.
    pub acquisition_samples: usize,
    /// CMA-ES refinements per iteration, from the best candidates. Default 3.
    pub acquisition_starts: usize,
    /// Acquisition evaluations of each CMA-ES refinement (checked per generation). Default 300.
    pub acquisition_evaluations: usize,
    /// Log-likelihood evaluations of each hyperparameter fit start. Default 100.
    pub hyper_evaluations: usize,
}

impl BayesOptOptions {
    /// Options with the defaults above for the given start and box.
    pub fn new(x0: Vec<f64>, lower: Vec<f64>, upper: Vec<f64>) -> Self {
        Self {
            x0,
            lower,
            upper,
            max_evaluations: 60,
            initial_points: 4,
            seed: 0,
            time_weighted: true,
            kernel: SurrogateKernel::Matern52,
            acquisition_samples: 1000,
            acquisition_starts: 3,
            acquisition_evaluations: 300,
            hyper_evaluations: 100,
        }
    }

    /// The start point and box.
    pub fn problem(&self) -> BoxProblem<'_> {
        BoxProblem::new(&self.x0, &self.lower, &self.upper)
    }

    /// Checks every field; the run itself never panics on options that pass.
    pub fn validate(&self) -> Result<(), OptimError> {
        self.problem().validate(BoundsRule::Finite)?;
        setting::at_least_one("max_evaluations", self.max_evaluations)?;
        setting::check(
            "initial_points",
            self.initial_points as f64,
            self.initial_points < self.max_evaluations,
            "less than max_evaluations (x0 is evaluated too)",
        )?;
        setting::at_least_one("acquisition_samples", self.acquisition_samples)?;
        setting::at_least_one("acquisition_starts", self.acquisition_starts)?;
        setting::at_least_one("acquisition_evaluations", self.acquisition_evaluations)?;
        setting::at_least_one("hyper_evaluations", self.hyper_evaluations)?;
        Ok(())
    }
}

/// One objective evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// The point, inside the closed box.
    pub x: Vec<f64>,
    /// The objective value; non-finite values are stored as `+inf`.
    pub value: f64,
    /// Measured or reported cost in seconds (at least 1e-9; NaN if the objective reported a
    /// non-finite cost).
    pub cost_s: f64,
}

/// The outcome of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct BayesOptResult {
    /// Best evaluated point and its value.
    pub best: BestPoint,
    /// Minimiser of the final surrogate mean over the box (not evaluated); `best.x` if no
    /// surrogate could be fitted.
    pub surrogate_x: Vec<f64>,
    /// Surrogate mean at `surrogate_x`, in objective units (`best.f` if no surrogate).
    pub surrogate_mean: f64,
    /// Objective evaluations, `max_evaluations`.
    pub evaluations: usize,
    /// Points chosen by the acquisition function (after the initial design).
    pub iterations: usize,
    /// Iterations whose point was drawn uniformly because no surrogate was available.
    pub model_failures: usize,
    /// Every evaluation in order: `x0`, the initial design, then the acquisitions.
    pub history: Vec<Evaluation>,
}

/// Minimises `f` over the box, timing each evaluation with `std::time::Instant`.
///
/// `f` is called sequentially, exactly `options.max_evaluations` times, only inside the closed
/// box. Errors only on invalid options. With `time_weighted = true` the choice of points depends
/// on the measured times; use [`minimize_with_cost`] or `time_weighted = false` for
/// reproducible runs.
pub fn minimize<F>(mut f: F, options: &BayesOptOptions) -> Result<BayesOptResult, OptimError>
where
    F: FnMut(&[f64]) -> f64,
{
    minimize_with_cost(
        |x: &[f64]| {
            let start = Instant::now();
            let v = f(x);
            (v, start.elapsed().as_secs_f64())
        },
        options,
    )
}

/// Minimises `f` over the box, where `f(x)` returns `(value, cost_s)`: the objective value and
/// the cost of the evaluation in seconds (or any positive unit), used by the time weighting.
pub fn minimize_with_cost<F>(
    mut f: F,
    options: &BayesOptOptions,
) -> Result<BayesOptResult, OptimError>
where
    F: FnMut(&[f64]) -> (f64, f64),
{
    options.validate()?;
    let d = options.x0.len();
    let (lower, upper) = (&options.lower, &options.upper);
    let to_box = |u: &[f64]| -> Vec<f64> {
        u.iter()
            .zip(lower.iter().zip(upper))
            .map(|(&u, (&l, &h))| (l + u * (h - l)).clamp(l, h))
            .collect()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);

    // Normalised points of the initial design: x0, then a Latin hypercube.
    let u0: Vec<f64> = options
        .x0
        .iter()
        .zip(lower.iter().zip(upper))
        .map(|(&x, (&l, &h))| ((x - l) / (h - l)).clamp(0.0, 1.0))
        .collect();
    let mut design = vec![u0];
    design.extend(latin_hypercube(options.initial_points, d, &mut rng));

    let mut history: Vec<Evaluation> = Vec::with_capacity(options.max_evaluations);
    let mut normalised: Vec<Vec<f64>> = Vec::with_capacity(options.max_evaluations);
    let mut evaluate =
        |u: Vec<f64>, history: &mut Vec<Evaluation>, normalised: &mut Vec<Vec<f64>>| {
            let x = to_box(&u);
            let (v, c) = f(&x);
            history.push(Evaluation {
                x,
                value: if v.is_finite() { v } else { f64::INFINITY },
                cost_s: if c.is_finite() {
                    c.max(MIN_COST_S)
                } else {
                    f64::NAN
                },
            });
            normalised.push(u);
        };
    for u in design {
        evaluate(u, &mut history, &mut normalised);
    }

    let mut value_theta: Option<Vec<f64>> = None;
    let mut cost_theta: Option<Vec<f64>> = None;
    let mut iterations = 0;
    let mut model_failures = 0;
    while history.len() < options.max_evaluations {
        iterations += 1;
        let seen = Observed {
            normalised: &normalised,
            history: &history,
            d,
        };
        let model = seen.value_model(options, value_theta.as_deref());
        let next = match model {
            Some(gp) => {
                value_theta = Some(gp.theta.clone());
                let cost = if options.time_weighted {
                    seen.cost_model(options, cost_theta.as_deref())
                } else {
                    CostModel::Constant
                };
                if let CostModel::Gp(g) = &cost {
                    cost_theta = Some(g.theta.clone());
                }
                let best = history
                    .iter()
                    .map(|e| e.value)
                    .fold(f64::INFINITY, f64::min);
                let acquisition = |u: &[f64]| {
                    let (mean, sd) = gp.predict(u);
                    log_expected_improvement(mean, sd, best) - cost.mean_log_cost(u)
                };
                let centres = seen.best_points(LOCAL_CENTRES);
                let (u, value) =
                    maximise(&acquisition, d, &normalised, &centres, options, &mut rng);
                if value > f64::NEG_INFINITY {
                    u
                } else {
                    uniform(d, &mut rng)
                }
            }
            None => {
                model_failures += 1;
                uniform(d, &mut rng)
            }
        };
        evaluate(next, &mut history, &mut normalised);
    }

    let (best_index, best_f) =
        history
            .iter()
            .enumerate()
            .fold((0, f64::INFINITY), |(bi, bf), (i, e)| {
                if e.value < bf { (i, e.value) } else { (bi, bf) }
            });
    let best_x = history[best_index].x.clone();
    let seen = Observed {
        normalised: &normalised,
        history: &history,
        d,
    };
    let (surrogate_x, surrogate_mean) = match seen.value_model(options, value_theta.as_deref()) {
        Some(gp) => {
            let neg_mean = |u: &[f64]| -gp.predict(u).0;
            let centres = seen.best_points(LOCAL_CENTRES);
            let (u, v) = maximise(&neg_mean, d, &normalised, &centres, options, &mut rng);
            if v.is_finite() {
                (to_box(&u), -v)
            } else {
                (best_x.clone(), best_f)
            }
        }
        None => (best_x.clone(), best_f),
    };
    Ok(BayesOptResult {
        best: BestPoint {
            x: best_x,
            f: best_f,
        },
        surrogate_x,
        surrogate_mean,
        evaluations: history.len(),
        iterations,
        model_failures,
        history,
    })
}

/// `k` points in `[0, 1]^d`, one in each of `k` equal slices of every coordinate.
fn latin_hypercube(k: usize, d: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<f64>> {
    let mut points = vec![vec![0.0; d]; k];
    for j in 0..d {
        let mut slots: Vec<usize> = (0..k).collect();
        // Fisher-Yates shuffle.
        for i in (1..k).rev() {
            let r = rng.random_range(0..=i);
            slots.swap(i, r);
        }
        for (p, &s) in points.iter_mut().zip(&slots) {
            p[j] = (s as f64 + rng.random_range(0.0..1.0)) / k as f64;
        }
    }
    points
}

fn uniform(d: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
    (0..d).map(|_| rng.random_range(0.0..=1.0)).collect()
}

/// Maximises `acq` over `[0, 1]^d`: random and local candidates, then CMA-ES from the best.
/// Returns the best point and value (`-inf` if every value was non-finite).
fn maximise<A>(
    acq: &A,
    d: usize,
    evaluated: &[Vec<f64>],
    centres: &[Vec<f64>],
    options: &BayesOptOptions,
    rng: &mut ChaCha8Rng,
) -> (Vec<f64>, f64)
where
    A: Fn(&[f64]) -> f64 + Sync,
{
    let score = |u: &[f64]| {
        let v = acq(u);
        if v.is_nan() { f64::NEG_INFINITY } else { v }
    };
    let mut candidates: Vec<Vec<f64>> = Vec::new();
    for _ in 0..options.acquisition_samples {
        candidates.push(uniform(d, rng));
    }
    if !centres.is_empty() {
        for k in 0..options.acquisition_samples {
            let c = &centres[k % centres.len()];
            candidates.push(
                c.iter()
                    .map(|&v| {
                        let z: f64 = StandardNormal.sample(rng);
                        (v + LOCAL_SD * z).clamp(0.0, 1.0)
                    })
                    .collect(),
            );
        }
    }
    candidates.extend(evaluated.iter().cloned());
    let values: Vec<f64> = candidates.iter().map(|u| score(u)).collect();
    let mut order: Vec<usize> = (0..candidates.len()).collect();
    // Highest first; ties keep the candidate order.
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let mut best = (candidates[order[0]].clone(), values[order[0]]);
    if best.1 == f64::NEG_INFINITY {
        return best;
    }
    for &i in order.iter().take(options.acquisition_starts) {
        if values[i] == f64::NEG_INFINITY {
            break;
        }
        let cma = CmaesOptions {
            lower: Some(vec![0.0; d]),
            upper: Some(vec![1.0; d]),
            max_evaluations: Some(options.acquisition_evaluations),
            seed: rng.random::<u64>(),
            threads: 1,
            ..CmaesOptions::new(candidates[i].clone(), vec![REFINE_SIGMA])
        };
        let negated = |u: &[f64]| {
            let v = score(u);
            if v > f64::NEG_INFINITY {
                -v
            } else {
                f64::INFINITY
            }
        };
        // The options are valid by construction; an error would only lose the refinement.
        if let Ok(r) = cmaes::minimize(negated, &cma)
            && -r.best.f > best.1
        {
            best = (r.best.x, -r.best.f);
        }
    }
    best
}

/// The predicted log cost: constant (no time weighting, or too few data) or a GP.
enum CostModel {
    Constant,
    Gp(Gp),
}

impl CostModel {
    fn mean_log_cost(&self, u: &[f64]) -> f64 {
        match self {
            CostModel::Constant => 0.0,
            CostModel::Gp(gp) => gp.predict(u).0,
        }
    }
}

/// The evaluations so far with their points in `[0, 1]^d`, what the surrogates are fitted to.
struct Observed<'a> {
    normalised: &'a [Vec<f64>],
    history: &'a [Evaluation],
    d: usize,
}

impl Observed<'_> {
    /// GP of the objective, infeasible values replaced by the worst finite one.
    fn value_model(&self, options: &BayesOptOptions, warm: Option<&[f64]>) -> Option<Gp> {
        let worst = self
            .history
            .iter()
            .map(|e| e.value)
            .filter(|v| v.is_finite())
            .fold(f64::NEG_INFINITY, f64::max);
        if worst == f64::NEG_INFINITY {
            return None;
        }
        let y: Vec<f64> = self
            .history
            .iter()
            .map(|e| if e.value.is_finite() { e.value } else { worst })
            .collect();
        let u: Vec<f64> = self.normalised.iter().flatten().copied().collect();
        Gp::fit(
            u,
            &y,
            self.d,
            options.kernel,
            warm,
            options.hyper_evaluations,
        )
    }

    /// GP of `ln cost` over the feasible evaluations with a known cost.
    fn cost_model(&self, options: &BayesOptOptions, warm: Option<&[f64]>) -> CostModel {
        let mut u = Vec::new();
        let mut y = Vec::new();
        for (p, e) in self.normalised.iter().zip(self.history) {
            if e.value.is_finite() && e.cost_s.is_finite() {
                u.extend_from_slice(p);
                y.push(e.cost_s.ln());
            }
        }
        // Equal costs carry no information (and unit cost is the common deterministic case).
        if y.len() < 2 || y.iter().all(|&v| v == y[0]) {
            return CostModel::Constant;
        }
        match Gp::fit(
            u,
            &y,
            self.d,
            options.kernel,
            warm,
            options.hyper_evaluations,
        ) {
            Some(gp) => CostModel::Gp(gp),
            None => CostModel::Constant,
        }
    }

    /// The normalised points of the `count` lowest values (finite ones only).
    fn best_points(&self, count: usize) -> Vec<Vec<f64>> {
        let history = self.history;
        let mut order: Vec<usize> = (0..history.len())
            .filter(|&i| history[i].value.is_finite())
            .collect();
        order.sort_by(|&a, &b| history[a].value.total_cmp(&history[b].value));
        order
            .into_iter()
            .take(count)
            .map(|i| self.normalised[i].clone())
            .collect()
    }
}

/// Unit-variance kernel at scaled distance `r`.
fn kernel_at(kind: SurrogateKernel, r2: f64) -> f64 {
    match kind {
        SurrogateKernel::Matern52 => {
            let a = (5.0 * r2).sqrt();
            (1.0 + a + a * a / 3.0) * (-a).exp()
        }
        SurrogateKernel::SquaredExponential => (-0.5 * r2).exp(),
    }
}

/// `g(r)` with `d k / d ln l_k = g(r) (Delta_k / l_k)^2` for the unit-variance kernel.
fn kernel_length_factor(kind: SurrogateKernel, r2: f64) -> f64 {
    match kind {
        SurrogateKernel::Matern52 => {
            let a = (5.0 * r2).sqrt();
            5.0 / 3.0 * (1.0 + a) * (-a).exp()
        }
        SurrogateKernel::SquaredExponential => (-0.5 * r2).exp(),
    }
}

/// Training data of a GP: normalised points (row-major `n x d`) and standardised values.
struct Training<'a> {
    u: &'a [f64],
    y: &'a [f64],
    n: usize,
    d: usize,
    kind: SurrogateKernel,
}

impl Training<'_> {
    /// Squared scaled distance between training points `i` and `j`.
    fn r2(&self, i: usize, j: usize, inv_ls: &[f64]) -> f64 {
        let (a, b) = (
            &self.u[i * self.d..(i + 1) * self.d],
            &self.u[j * self.d..(j + 1) * self.d],
        );
        a.iter()
            .zip(b)
            .zip(inv_ls)
            .map(|((p, q), s)| ((p - q) * s).powi(2))
            .sum()
    }

    /// `K + sn2 I` for the log hyperparameters `theta = [ln l_1..d, ln sf2, ln sn2]`.
    fn covariance(&self, theta: &[f64]) -> Mat<f64> {
        let d = self.d;
        let inv_ls: Vec<f64> = theta[..d].iter().map(|t| (-t).exp()).collect();
        let (sf2, sn2) = (theta[d].exp(), theta[d + 1].exp());
        let mut k = Mat::<f64>::zeros(self.n, self.n);
        for i in 0..self.n {
            k[(i, i)] = sf2 + sn2;
            for j in 0..i {
                let v = sf2 * kernel_at(self.kind, self.r2(i, j, &inv_ls));
                k[(i, j)] = v;
                k[(j, i)] = v;
            }
        }
        k
    }

    /// Negative log marginal likelihood, `+inf` if the covariance is not positive definite.
    fn neg_lml(&self, theta: &[f64]) -> f64 {
        let Ok(llt) = self.covariance(theta).llt(Side::Lower) else {
            return f64::INFINITY;
        };
        let l = llt.L();
        let r = Mat::<f64>::from_fn(self.n, 1, |i, _| self.y[i]);
        let alpha = llt.solve(&r);
        let quad: f64 = (0..self.n).map(|i| self.y[i] * alpha[(i, 0)]).sum();
        let half_log_det: f64 = (0..self.n).map(|i| l[(i, i)].ln()).sum();
        let v = 0.5 * quad + half_log_det + 0.5 * self.n as f64 * (2.0 * std::f64::consts::PI).ln();
        if v.is_finite() { v } else { f64::INFINITY }
    }

    /// Gradient of [`Self::neg_lml`]: `-1/2 tr((alpha alpha' - K^-1) dK/dtheta)`.
    fn neg_lml_gradient(&self, theta: &[f64], g: &mut [f64]) -> bool {
        let (n, d) = (self.n, self.d);
        let Ok(llt) = self.covariance(theta).llt(Side::Lower) else {
            return false;
        };
        let r = Mat::<f64>::from_fn(n, 1, |i, _| self.y[i]);
        let alpha = llt.solve(&r);
        let inv = llt.inverse();
        let inv_ls: Vec<f64> = theta[..d].iter().map(|t| (-t).exp()).collect();
        let (sf2, sn2) = (theta[d].exp(), theta[d + 1].exp());
        g.iter_mut().for_each(|v| *v = 0.0);
        let mut trace_w = 0.0;
        for i in 0..n {
            let wii = alpha[(i, 0)] * alpha[(i, 0)] - inv[(i, i)];
            trace_w += wii;
            let ui = &self.u[i * d..(i + 1) * d];
            for j in 0..i {
                let w = alpha[(i, 0)] * alpha[(j, 0)] - inv[(i, j)];
                let r2 = self.r2(i, j, &inv_ls);
                // Both (i, j) and (j, i): the factor 1/2 cancels.
                g[d] -= w * sf2 * kernel_at(self.kind, r2);
                let factor = w * sf2 * kernel_length_factor(self.kind, r2);
                let uj = &self.u[j * d..(j + 1) * d];
                for k in 0..d {
                    let s = (ui[k] - uj[k]) * inv_ls[k];
                    g[k] -= factor * s * s;
                }
            }
        }
        g[d] -= 0.5 * sf2 * trace_w;
        g[d + 1] = -0.5 * sn2 * trace_w;
        g.iter().all(|v| v.is_finite())
    }
}

/// A fitted GP on normalised inputs.
#[derive(Debug, Clone)]
struct Gp {
    kind: SurrogateKernel,
    d: usize,
    n: usize,
    u: Vec<f64>,
    inv_ls: Vec<f64>,
    sf2: f64,
    /// Cholesky factor of `K + sn2 I`, row-major lower triangle.
    l: Vec<f64>,
    /// `(K + sn2 I)^-1 y` (standardised).
    alpha: Vec<f64>,
    y_mean: f64,
    y_std: f64,
    /// Fitted log hyperparameters, the warm start of the next fit.
    theta: Vec<f64>,
}

impl Gp {
    /// Fits the hyperparameters by maximum likelihood from `warm` (if any) and the default
    /// start, keeping the better; None if no start gives a positive-definite covariance.
    fn fit(
        u: Vec<f64>,
        y_raw: &[f64],
        d: usize,
        kind: SurrogateKernel,
        warm: Option<&[f64]>,
        budget: usize,
    ) -> Option<Gp> {
        let n = y_raw.len();
        let y_mean = y_raw.iter().sum::<f64>() / n as f64;
        let var = y_raw.iter().map(|v| (v - y_mean).powi(2)).sum::<f64>() / n as f64;
        let y_std = if var.sqrt() > 1e-12 * y_mean.abs().max(1.0) {
            var.sqrt()
        } else {
            1.0
        };
        let y: Vec<f64> = y_raw.iter().map(|v| (v - y_mean) / y_std).collect();
        let data = Training {
            u: &u,
            y: &y,
            n,
            d,
            kind,
        };
        let mut lower = vec![LENGTH_SCALE_RANGE.0.ln(); d];
        lower.extend([SIGNAL_VARIANCE_RANGE.0.ln(), NOISE_VARIANCE_RANGE.0.ln()]);
        let mut upper = vec![LENGTH_SCALE_RANGE.1.ln(); d];
        upper.extend([SIGNAL_VARIANCE_RANGE.1.ln(), NOISE_VARIANCE_RANGE.1.ln()]);
        let mut default = vec![DEFAULT_LENGTH_SCALE.ln(); d];
        default.extend([0.0, DEFAULT_NOISE_VARIANCE.ln()]);
        let mut starts = Vec::new();
        if let Some(w) = warm.filter(|w| w.len() == d + 2) {
            starts.push(w.to_vec());
        }
        starts.push(default);

        let mut best: Option<(Vec<f64>, f64)> = None;
        for x0 in starts {
            let o = InteriorPointOptions {
                max_evaluations: budget,
                tol: HYPER_TOL,
                ..InteriorPointOptions::new(x0, lower.clone(), upper.clone())
            };
            let Ok(r) = interior_point::minimize_with_gradient(
                |t: &[f64]| data.neg_lml(t),
                |t: &[f64], g: &mut [f64]| data.neg_lml_gradient(t, g),
                &o,
            ) else {
                continue;
            };
            if r.best.f.is_finite() && best.as_ref().is_none_or(|b| r.best.f < b.1) {
                best = Some((r.best.x, r.best.f));
            }
        }
        let (theta, _) = best?;
        let llt = data.covariance(&theta).llt(Side::Lower).ok()?;
        let lm = llt.L();
        let mut l = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..=i {
                l[i * n + j] = lm[(i, j)];
            }
        }
        let r = Mat::<f64>::from_fn(n, 1, |i, _| y[i]);
        let a = llt.solve(&r);
        let alpha: Vec<f64> = (0..n).map(|i| a[(i, 0)]).collect();
        Some(Gp {
            kind,
            d,
            n,
            inv_ls: theta[..d].iter().map(|t| (-t).exp()).collect(),
            sf2: theta[d].exp(),
            u,
            l,
            alpha,
            y_mean,
            y_std,
            theta,
        })
    }

    /// Posterior mean and standard deviation of the latent function at normalised `x`, in the
    /// units of the training values.
    fn predict(&self, x: &[f64]) -> (f64, f64) {
        let (n, d) = (self.n, self.d);
        let mut v: Vec<f64> = (0..n)
            .map(|i| {
                let ui = &self.u[i * d..(i + 1) * d];
                let r2: f64 = ui
                    .iter()
                    .zip(x)
                    .zip(&self.inv_ls)
                    .map(|((p, q), s)| ((p - q) * s).powi(2))
                    .sum();
                self.sf2 * kernel_at(self.kind, r2)
            })
            .collect();
        let mean: f64 = v.iter().zip(&self.alpha).map(|(k, a)| k * a).sum();
        // v <- L^-1 k by forward substitution.
        for i in 0..n {
            let row = &self.l[i * n..i * n + i];
            let s: f64 = row.iter().zip(&v[..i]).map(|(l, v)| l * v).sum();
            v[i] = (v[i] - s) / self.l[i * n + i];
        }
        let var = (self.sf2 - v.iter().map(|v| v * v).sum::<f64>()).max(0.0);
        (self.y_mean + self.y_std * mean, self.y_std * var.sqrt())
    }
}

/// `erf(x)` by its Maclaurin series; accurate to about 1e-15 for `|x| <= 1.5`.
fn erf_series(x: f64) -> f64 {
    let mut term = x;
    let mut sum = 0.0;
    for n in 0..200 {
        let v = term / (2 * n + 1) as f64;
        sum += v;
        if v.abs() <= 1e-17 * sum.abs() {
            break;
        }
        term *= -x * x / (n + 1) as f64;
    }
    std::f64::consts::FRAC_2_SQRT_PI * sum
}

/// Tail of the continued fraction of the Mills ratio: `c` with
/// `Phi(-t) / phi(t) = 1 / (t + c)`, `c = 1 / (t + 2 / (t + 3 / (t + ...)))`, for `t >= 2`.
fn mills_tail(t: f64) -> f64 {
    let mut c = 0.0;
    for k in (2..=MILLS_TERMS).rev() {
        c = k as f64 / (t + c);
    }
    1.0 / (t + c)
}

/// `ln phi(z)` of the standard normal density.
fn ln_normal_pdf(z: f64) -> f64 {
    -0.5 * z * z - 0.5 * (2.0 * std::f64::consts::PI).ln()
}

/// Standard normal CDF.
fn normal_cdf(z: f64) -> f64 {
    if z.abs() <= 2.0 {
        0.5 * (1.0 + erf_series(z / std::f64::consts::SQRT_2))
    } else {
        let t = z.abs();
        let tail = ln_normal_pdf(t).exp() / (t + mills_tail(t));
        if z < 0.0 { tail } else { 1.0 - tail }
    }
}

/// `ln h(z)`, `h(z) = z Phi(z) + phi(z)`, without cancellation for very negative `z`.
fn ln_h(z: f64) -> f64 {
    if z >= -2.0 {
        (z * normal_cdf(z) + ln_normal_pdf(z).exp()).ln()
    } else {
        // h(-t) = phi(t) (1 - t R(t)) with R(t) = 1 / (t + c): 1 - t R = c / (t + c).
        let t = -z;
        let c = mills_tail(t);
        ln_normal_pdf(t) + c.ln() - (t + c).ln()
    }
}

/// `ln EI` for minimisation with incumbent `best`: `EI = sd h((best - mean) / sd)`.
fn log_expected_improvement(mean: f64, sd: f64, best: f64) -> f64 {
    if sd > 0.0 && sd.is_finite() {
        sd.ln() + ln_h((best - mean) / sd)
    } else if best > mean {
        (best - mean).ln()
    } else {
        f64::NEG_INFINITY
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn branin(x: &[f64]) -> f64 {
        let (a, b, c) = (
            1.0,
            5.1 / (4.0 * std::f64::consts::PI.powi(2)),
            5.0 / std::f64::consts::PI,
        );
        let (r, s, t) = (6.0, 10.0, 1.0 / (8.0 * std::f64::consts::PI));
        a * (x[1] - b * x[0] * x[0] + c * x[0] - r).powi(2) + s * (1.0 - t) * x[0].cos() + s
    }
    const BRANIN_MIN: f64 = 0.397_887_357_729_738;

    fn shifted_quadratic(x: &[f64]) -> f64 {
        (x[0] - 1.3).powi(2) + 2.0 * (x[1] + 0.7).powi(2) + 0.5 * (x[0] - 1.3) * (x[1] + 0.7)
    }

    fn inside(x: &[f64], o: &BayesOptOptions) -> bool {
        x.iter()
            .zip(o.lower.iter().zip(&o.upper))
            .all(|(v, (l, u))| l <= v && v <= u)
    }

    fn unit_cost<F: Fn(&[f64]) -> f64>(f: F) -> impl FnMut(&[f64]) -> (f64, f64) {
        move |x: &[f64]| (f(x), 1.0)
    }

    fn same_bits(a: &BayesOptResult, b: &BayesOptResult) -> bool {
        let bits = |r: &BayesOptResult| -> Vec<u64> {
            r.history
                .iter()
                .flat_map(|e| e.x.iter().chain([&e.value]).map(|v| v.to_bits()))
                .chain(r.surrogate_x.iter().map(|v| v.to_bits()))
                .chain([r.surrogate_mean.to_bits()])
                .collect()
        };
        bits(a) == bits(b)
    }

    #[test]
    fn normal_functions_match_reference_values() {
        // Reference values from double-precision erfc.
        for (z, cdf) in [
            (-3.0, 0.001_349_898_031_630_095_7),
            (-1.5, 0.066_807_201_268_858_09),
            (0.0, 0.5),
            (0.7, 0.758_036_347_776_927),
            (2.5, 0.993_790_334_674_223_8),
            (5.0, 0.999_999_713_348_428_1),
        ] {
            assert!((normal_cdf(z) / cdf - 1.0).abs() < 1e-12, "Phi({z})");
        }
        for (z, lnh) in [
            (-5.0, -16.744_301_162_661),
            (-3.0, -7.869_686_059_603_04),
            (-1.5, -3.529_935_920_805_710_4),
            (0.0, -0.918_938_533_204_672_7),
            (0.7, -0.170_931_419_224_740_62),
            (5.0, 1.609_437_923_126_431_3),
        ] {
            assert!(
                (ln_h(z) - lnh).abs() < 1e-9 * lnh.abs().max(1.0),
                "ln h({z})"
            );
        }
        // Continuity at the switch and the asymptote ln h(z) ~ ln phi(z) - 2 ln |z| far out.
        assert!((ln_h(-2.0 - 1e-12) - ln_h(-2.0)).abs() < 1e-9);
        let z = -1e4_f64;
        assert!((ln_h(z) - (ln_normal_pdf(z) - 2.0 * z.abs().ln())).abs() < 1e-6);
        assert!(log_expected_improvement(0.0, 1e-3, -1.0) > f64::NEG_INFINITY);
        assert_eq!(log_expected_improvement(1.0, 0.0, 0.0), f64::NEG_INFINITY);
    }

    #[test]
    fn lml_gradient_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (n, d) = (15, 3);
        let u: Vec<f64> = (0..n * d).map(|_| rng.random_range(0.0..1.0)).collect();
        let y: Vec<f64> = (0..n)
            .map(|i| (3.0 * u[i * d]).sin() + u[i * d + 1] * u[i * d + 2])
            .collect();
        for kind in [
            SurrogateKernel::Matern52,
            SurrogateKernel::SquaredExponential,
        ] {
            let data = Training {
                u: &u,
                y: &y,
                n,
                d,
                kind,
            };
            let theta = [-0.7, 0.2, -1.1, 0.3, -4.0];
            let mut g = [0.0; 5];
            assert!(data.neg_lml_gradient(&theta, &mut g));
            for k in 0..5 {
                let h = 1e-6;
                let (mut p, mut m) = (theta, theta);
                p[k] += h;
                m[k] -= h;
                let fd = (data.neg_lml(&p) - data.neg_lml(&m)) / (2.0 * h);
                assert!(
                    (g[k] - fd).abs() < 1e-5 * fd.abs().max(1.0),
                    "{kind:?} theta[{k}]: {} vs {fd}",
                    g[k]
                );
            }
        }
    }

    #[test]
    fn gp_interpolates_its_data() {
        let u: Vec<f64> = (0..8).map(|i| i as f64 / 7.0).collect();
        let y: Vec<f64> = u.iter().map(|v| (4.0 * v).sin() * 3.0 + 10.0).collect();
        let gp = Gp::fit(u.clone(), &y, 1, SurrogateKernel::Matern52, None, 100).expect("fit");
        for (x, v) in u.iter().zip(&y) {
            let (m, sd) = gp.predict(&[*x]);
            assert!((m - v).abs() < 1e-2, "{m} vs {v}");
            assert!(sd < 0.05, "{sd}");
        }
        let (_, sd_between) = gp.predict(&[0.5 / 7.0]);
        assert!(sd_between > gp.predict(&[0.0]).1);
    }

    #[test]
    fn finds_the_branin_minimum_within_budget() {
        let o = BayesOptOptions {
            time_weighted: false,
            seed: 3,
            ..BayesOptOptions::new(vec![0.0, 0.0], vec![-5.0, 0.0], vec![10.0, 15.0])
        };
        let mut points = Vec::new();
        let r = minimize(
            |x: &[f64]| {
                points.push(x.to_vec());
                branin(x)
            },
            &o,
        )
        .expect("valid options");
        assert_eq!(r.evaluations, 60);
        assert_eq!(points.len(), 60);
        assert_eq!(points[0], vec![0.0, 0.0], "x0 is evaluated first");
        assert!(points.iter().all(|p| inside(p, &o)));
        // Seeds 0..6 reach within 2.2e-4 (best) and 4.1e-4 (surrogate) of the minimum.
        assert!(r.best.f < BRANIN_MIN + 1e-3, "{}", r.best.f);
        assert_eq!(r.best.f, branin(&r.best.x));
        // The surrogate minimum is near one of the three global minima.
        let f_surrogate = branin(&r.surrogate_x);
        assert!(
            f_surrogate < BRANIN_MIN + 5e-3,
            "{:?} {f_surrogate}",
            r.surrogate_x
        );
        assert!(
            (r.surrogate_mean - BRANIN_MIN).abs() < 5e-3,
            "{}",
            r.surrogate_mean
        );
        assert!(inside(&r.surrogate_x, &o));
        assert_eq!(r.iterations, 55);
        assert_eq!(r.model_failures, 0);
    }

    #[test]
    fn finds_a_shifted_quadratic_minimum() {
        let o = BayesOptOptions {
            max_evaluations: 30,
            ..BayesOptOptions::new(vec![-2.0, 2.0], vec![-3.0; 2], vec![3.0; 2])
        };
        let r = minimize_with_cost(unit_cost(shifted_quadratic), &o).expect("valid options");
        assert!(r.best.f < 1e-3, "{r:?}");
        assert!((r.surrogate_x[0] - 1.3).abs() < 0.02 && (r.surrogate_x[1] + 0.7).abs() < 0.02);
        assert!(r.history.iter().all(|e| inside(&e.x, &o)));
    }

    #[test]
    fn same_seed_gives_identical_results() {
        // A deterministic cost proxy exercises the time weighting reproducibly.
        let f = |x: &[f64]| (shifted_quadratic(x), 0.01 * (1.0 + x[0].abs()));
        let o = BayesOptOptions {
            max_evaluations: 20,
            seed: 11,
            ..BayesOptOptions::new(vec![0.5, 0.5], vec![-3.0; 2], vec![3.0; 2])
        };
        let a = minimize_with_cost(f, &o).expect("valid");
        let b = minimize_with_cost(f, &o).expect("valid");
        assert!(same_bits(&a, &b));
        let c = minimize_with_cost(f, &BayesOptOptions { seed: 12, ..o }).expect("valid");
        assert!(!same_bits(&a, &c), "the seed must matter");
        assert_eq!(a.history[0].x, vec![0.5, 0.5]);
    }

    #[test]
    fn time_weighting_prefers_cheap_regions() {
        // Two equal minima; the right half of the box is 50 times as expensive.
        let f = |x: &[f64]| {
            let v = (x[0].abs() - 1.5).powi(2) + x[1] * x[1];
            (v, if x[0] > 0.0 { 50.0 } else { 1.0 })
        };
        let base = BayesOptOptions {
            max_evaluations: 30,
            seed: 2,
            ..BayesOptOptions::new(vec![0.0, 2.0], vec![-3.0; 2], vec![3.0; 2])
        };
        let expensive = |r: &BayesOptResult| r.history.iter().filter(|e| e.x[0] > 0.0).count();
        let weighted = minimize_with_cost(f, &base).expect("valid");
        let plain = minimize_with_cost(
            f,
            &BayesOptOptions {
                time_weighted: false,
                ..base
            },
        )
        .expect("valid");
        assert!(
            expensive(&weighted) < expensive(&plain),
            "{} vs {}",
            expensive(&weighted),
            expensive(&plain)
        );
        assert!(weighted.best.f < 0.05, "{}", weighted.best.f);
    }

    #[test]
    fn infinite_values_are_handled() {
        // +inf (and NaN) where x0 + x1 > 1; the quadratic's minimum (1.3, -0.7) is feasible.
        let f = |x: &[f64]| {
            if x[0] + x[1] > 1.0 {
                f64::INFINITY
            } else if x[0] < -2.5 {
                f64::NAN
            } else {
                shifted_quadratic(x)
            }
        };
        let o = BayesOptOptions {
            max_evaluations: 30,
            time_weighted: false,
            ..BayesOptOptions::new(vec![-1.0, -1.0], vec![-3.0; 2], vec![3.0; 2])
        };
        let r = minimize_with_cost(unit_cost(f), &o).expect("valid");
        assert!(r.best.f < 1e-2, "{r:?}");
        assert!(r.history.iter().all(|e| !e.value.is_nan()));
        assert_eq!(r.model_failures, 0);

        // Nothing finite at all: the run still spends its budget and reports +inf.
        let o = BayesOptOptions {
            max_evaluations: 8,
            ..o
        };
        let r = minimize_with_cost(unit_cost(|_: &[f64]| f64::INFINITY), &o).expect("valid");
        assert_eq!((r.evaluations, r.best.f), (8, f64::INFINITY));
        assert_eq!(r.best.x, vec![-1.0, -1.0]);
        assert_eq!(r.surrogate_x, r.best.x);
        assert!(r.history.iter().all(|e| inside(&e.x, &o)));
        assert_eq!(r.model_failures, 3);
    }

    #[test]
    fn runs_in_the_planner_dimension() {
        // 12 coordinates (4 waypoints x (x, y, altitude)) with a short budget: every point in
        // the box, the start improved on.
        let n = 12;
        let lower: Vec<f64> = (0..n).map(|i| [-15.0, -15.0, 1.0][i % 3]).collect();
        let upper: Vec<f64> = (0..n).map(|i| [15.0, 15.0, 26.0][i % 3]).collect();
        let x0: Vec<f64> = (0..n).map(|i| [5.0, -5.0, 20.0][i % 3]).collect();
        let f = |x: &[f64]| {
            x.iter()
                .enumerate()
                .map(|(i, v)| (v - [2.0, 1.0, 8.0][i % 3]).powi(2) / 100.0)
                .sum::<f64>()
        };
        let o = BayesOptOptions {
            max_evaluations: 20,
            time_weighted: false,
            ..BayesOptOptions::new(x0.clone(), lower, upper)
        };
        let r = minimize_with_cost(unit_cost(f), &o).expect("valid");
        assert!(r.best.f < f(&x0));
        assert!(r.history.iter().all(|e| inside(&e.x, &o)));
    }

    #[test]
    fn x0_outside_the_box_is_clamped() {
        let o = BayesOptOptions {
            max_evaluations: 3,
            initial_points: 1,
            ..BayesOptOptions::new(vec![9.0, -9.0], vec![-3.0; 2], vec![3.0; 2])
        };
        let r = minimize_with_cost(unit_cost(shifted_quadratic), &o).expect("valid");
        assert_eq!(r.history[0].x, vec![3.0, -3.0]);
        assert_eq!((r.evaluations, r.iterations), (3, 1));
    }

    #[test]
    fn bad_options_are_rejected() {
        let good = || BayesOptOptions::new(vec![0.0; 2], vec![-1.0; 2], vec![1.0; 2]);
        let err = |o: BayesOptOptions| minimize(shifted_quadratic, &o).err();
        assert!(good().validate().is_ok());
        assert_eq!(
            err(BayesOptOptions::new(vec![], vec![], vec![])),
            Some(OptimError::EmptyDimension)
        );
        assert_eq!(
            err(BayesOptOptions {
                lower: vec![-1.0; 3],
                ..good()
            }),
            Some(OptimError::LengthMismatch {
                what: "lower",
                expected: 2,
                got: 3
            })
        );
        assert!(matches!(
            err(BayesOptOptions {
                x0: vec![f64::NAN, 0.0],
                ..good()
            }),
            Some(OptimError::NonFiniteX0 { index: 0, .. })
        ));
        for (l, u) in [
            (1.0, 1.0),
            (2.0, 1.0),
            (f64::NEG_INFINITY, 1.0),
            (0.0, f64::NAN),
        ] {
            assert!(matches!(
                err(BayesOptOptions {
                    lower: vec![-1.0, l],
                    upper: vec![1.0, u],
                    ..good()
                }),
                Some(OptimError::InvalidBounds { index: 1, .. })
            ));
        }
        let cases = [
            (
                BayesOptOptions {
                    max_evaluations: 0,
                    ..good()
                },
                "max_evaluations",
            ),
            (
                BayesOptOptions {
                    initial_points: 60,
                    ..good()
                },
                "initial_points",
            ),
            (
                BayesOptOptions {
                    acquisition_samples: 0,
                    ..good()
                },
                "acquisition_samples",
            ),
            (
                BayesOptOptions {
                    acquisition_starts: 0,
                    ..good()
                },
                "acquisition_starts",
            ),
            (
                BayesOptOptions {
                    acquisition_evaluations: 0,
                    ..good()
                },
                "acquisition_evaluations",
            ),
            (
                BayesOptOptions {
                    hyper_evaluations: 0,
                    ..good()
                },
                "hyper_evaluations",
            ),
        ];
        for (o, field) in cases {
            match err(o) {
                Some(e @ OptimError::InvalidSetting { name, .. }) => {
                    assert_eq!(name, field);
                    assert!(e.to_string().starts_with(field), "{e}");
                }
                other => panic!("{field}: {other:?}"),
            }
        }
        let e = err(BayesOptOptions {
            initial_points: 60,
            ..good()
        })
        .expect("invalid");
        assert_eq!(
            e.to_string(),
            "initial_points = 60 is invalid: must be less than max_evaluations (x0 is evaluated too)"
        );
    }
}
