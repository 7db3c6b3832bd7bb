//! CMA-ES (Hansen 2006) with box bounds and an ask/tell interface.
//!
//! This is the standard (mu/mu_w, lambda)-CMA-ES of Hansen's tutorial ("The
//! CMA Evolution Strategy: A Tutorial", and "The CMA Evolution Strategy: A
//! Comparing Review", 2006): weighted recombination with positive weights,
//! cumulative step-size adaptation, rank-one plus rank-mu covariance update
//! with `h_sigma` stalling, and a lazily refreshed eigendecomposition of `C`.
//! The planner uses it to optimise the waypoints of a polynomial trajectory
//! (Popovic et al., IROS 2017, use lambda = 25 and 45 iterations).
//!
//! # Choices
//!
//! * **Per-coordinate initial step sizes.** As MATLAB `cmaes.m` does for a
//!   vector `insigma` (which the authors used), the scalar step size starts at
//!   `sigma = max(sigma0)` and the covariance at
//!   `C0 = diag((sigma0 / sigma)^2)`. The sampling distribution is then
//!   exactly `N(x0, diag(sigma0^2))`, and `sigma` stays in the units of the
//!   largest initial step (metres for waypoints).
//! * **Box bounds.** Candidates are sampled unconstrained; each one is
//!   projected onto the box and the objective is evaluated at the projection
//!   (so every evaluated point, and hence the returned best point, is
//!   feasible). For ranking, a penalty `sum_i gamma_i (x_i - proj(x)_i)^2 /
//!   xi_i` is added, following the boundary handling of Hansen et al. (IEEE
//!   TEVC 2009) used by `cmaes.m`: the weights `gamma_i` are set from the
//!   interquartile range of recent fitness values when the mean first leaves
//!   the box, and grow while the mean is far outside and still moving away;
//!   `xi_i` rescales by the coordinate's variance. Projection alone gives
//!   every candidate beyond a bound the same value, so the mean would drift
//!   away from the box without limit; the penalty pulls it back to the bound
//!   while the update still sees the unmodified samples. (Growing the weights
//!   also while the mean is already returning over-penalises the bounded
//!   coordinates and stalled the interior ones of a mixed problem at 5e-6.)
//!   Resampling was rejected because it biases the step-size adaptation and
//!   can loop for a long time when the optimum sits on a bound in several
//!   coordinates.
//! * **`x0` outside the bounds** is repaired (projected into the box) rather
//!   than rejected, so that a warm start that is off by rounding still works.
//! * **Non-finite objective values** (NaN, +inf and -inf) rank worst, ties in
//!   the order of the candidates. They never become the best point.

use std::collections::VecDeque;

use crate::problem::{BestPoint, BoundsRule, BoxProblem, OptimError, project, setting};
use faer::{Mat, Side};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Threshold on `max(eig C) / min(eig C)` above which the search stops:
/// beyond it the eigendecomposition loses too much relative accuracy.
const MAX_CONDITION: f64 = 1e14;
/// `sigma * sqrt(max eig C)` growing by this factor over the initial step
/// means the search diverges (e.g. an objective unbounded below).
const TOL_UP_SIGMA: f64 = 1e20;

/// Why the search stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// The best value reached `target`.
    TargetReached,
    /// `max_iterations` generations were run.
    MaxIterations,
    /// At least `max_evaluations` objective evaluations were spent.
    MaxEvaluations,
    /// The ranked values of the recent generations span less than `tol_fun`.
    TolFun,
    /// All coordinate-wise standard deviations and the evolution path are
    /// below `tol_x`.
    TolX,
    /// The step size grew by more than 1e20: the search diverges.
    TolUpSigma,
    /// The condition number of `C` exceeds 1e14.
    ConditionCov,
    /// A step of a tenth of a standard deviation along a principal axis no
    /// longer changes the mean (floating-point resolution reached).
    NoEffectAxis,
    /// A step of a fifth of a standard deviation in a coordinate no longer
    /// changes the mean.
    NoEffectCoord,
    /// The state became non-finite or the eigendecomposition failed.
    NumericalFailure,
}

/// Options of a CMA-ES run. Build with [`CmaesOptions::new`] and override
/// fields with struct-update syntax.
#[derive(Debug, Clone, PartialEq)]
pub struct CmaesOptions {
    /// Initial mean; projected into the bounds if outside.
    pub x0: Vec<f64>,
    /// Initial standard deviations, one per coordinate, or a single value
    /// used for all coordinates.
    pub sigma0: Vec<f64>,
    /// Population size; `None` gives `4 + floor(3 ln n)`.
    pub lambda: Option<usize>,
    /// Maximum number of generations; `None` gives
    /// `1000 (n + 5)^2 / sqrt(lambda)` (the `cmaes.m` default).
    pub max_iterations: Option<usize>,
    /// Maximum number of evaluations, checked after each generation (so a
    /// run may finish the generation that crosses it); `None` = unlimited.
    pub max_evaluations: Option<usize>,
    /// Lower bounds (may contain `-inf`); `None` = unbounded below.
    pub lower: Option<Vec<f64>>,
    /// Upper bounds (may contain `+inf`); `None` = unbounded above.
    pub upper: Option<Vec<f64>>,
    /// Seed of the ChaCha8 generator that draws all samples.
    pub seed: u64,
    /// Stop when the ranked values of the last `10 + ceil(30 n / lambda)`
    /// generations span less than this; 0 disables.
    pub tol_fun: f64,
    /// Stop when every `sigma * sqrt(C_ii)` and `sigma * |p_c,i|` is below
    /// this; `None` gives `1e-11 * max(sigma0)`, 0 disables.
    pub tol_x: Option<f64>,
    /// Stop as soon as the best value is at most this.
    pub target: Option<f64>,
    /// Worker threads of [`minimize`]; 0 = `available_parallelism`.
    pub threads: usize,
}

impl CmaesOptions {
    /// Options with the defaults of the tutorial for the given start.
    pub fn new(x0: Vec<f64>, sigma0: Vec<f64>) -> Self {
        Self {
            x0,
            sigma0,
            lambda: None,
            max_iterations: None,
            max_evaluations: None,
            lower: None,
            upper: None,
            seed: 0,
            tol_fun: 1e-12,
            tol_x: None,
            target: None,
            threads: 0,
        }
    }
}

/// The outcome of a run (or the current state of an ask/tell loop).
#[derive(Debug, Clone, PartialEq)]
pub struct CmaesResult {
    /// Best evaluated point, always inside the bounds, and its value (without penalty). If no
    /// evaluation returned a finite value the point is the first evaluated one (or the
    /// repaired `x0` before any evaluation).
    pub best: BestPoint,
    /// The last generation's point of lowest raw (unpenalised) finite value, which MATLAB
    /// `cmaes.m` returns as `xmin` (with the final mean, if that evaluates lower); the
    /// last generation's first point, and `+inf`, when none was finite or before any `tell`.
    pub generation_best_x: Vec<f64>,
    /// Objective value at `generation_best_x`.
    pub generation_best_f: f64,
    /// Objective evaluations, always `lambda * iterations`.
    pub evaluations: usize,
    /// Completed generations.
    pub iterations: usize,
    /// Final distribution mean; may lie slightly outside the bounds.
    pub mean: Vec<f64>,
    /// `mean` projected into the bounds, the point `cmaes.m` evaluates at the end.
    pub mean_in_bounds: Vec<f64>,
    /// Final global step size.
    pub sigma: f64,
    /// `None` while the termination criteria are not met.
    pub stop_reason: Option<StopReason>,
}

/// Population size of the tutorial, `4 + floor(3 ln n)`.
pub fn default_population_size(n: usize) -> usize {
    4 + (3.0 * (n.max(1) as f64).ln()).floor() as usize
}

/// A population handed out by `ask` and waiting for `tell`.
#[derive(Debug, Clone)]
struct Pending {
    /// Standard-normal draws.
    z: Vec<Vec<f64>>,
    /// `B D z`, the steps in units of `sigma`.
    y: Vec<Vec<f64>>,
    /// `m + sigma y` projected into the bounds: the points to evaluate.
    feasible: Vec<Vec<f64>>,
    /// Squared distance of the raw sample to the box, per coordinate.
    excess_sq: Vec<Vec<f64>>,
}

/// Adaptive penalty weights of the boundary handling.
#[derive(Debug, Clone)]
struct BoundPenalty {
    gamma: Vec<f64>,
    initialised: bool,
    /// Interquartile ranges of the raw fitness of recent generations.
    iqr_history: VecDeque<f64>,
    history_len: usize,
}

/// CMA-ES state for the ask/tell interface.
#[derive(Debug, Clone)]
pub struct Cmaes {
    n: usize,
    lambda: usize,
    weights: Vec<f64>,
    mu_eff: f64,
    c_sigma: f64,
    d_sigma: f64,
    c_c: f64,
    c_1: f64,
    c_mu: f64,
    /// `E ||N(0, I)||`.
    chi_n: f64,
    eigen_gap: f64,

    mean: Vec<f64>,
    sigma: f64,
    sigma0: f64,
    /// Covariance, row-major `n x n`, kept exactly symmetric.
    c: Vec<f64>,
    /// Eigenvectors of `C` as columns, row-major `n x n`.
    b: Vec<f64>,
    /// Square roots of the eigenvalues of `C`.
    d: Vec<f64>,
    eigen_iteration: usize,
    p_sigma: Vec<f64>,
    p_c: Vec<f64>,

    /// Mean before the last update, to see where it is heading.
    previous_mean: Vec<f64>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    bounded: bool,
    penalty: BoundPenalty,

    rng: ChaCha8Rng,
    pending: Option<Pending>,
    iterations: usize,
    evaluations: usize,
    best_x: Vec<f64>,
    best_f: f64,
    generation_best_x: Vec<f64>,
    generation_best_f: f64,
    evaluated_any: bool,
    /// Best ranked value of each recent generation, for `tol_fun`.
    best_history: VecDeque<f64>,
    best_history_len: usize,

    max_iterations: usize,
    max_evaluations: Option<usize>,
    tol_fun: f64,
    tol_x: f64,
    target: Option<f64>,
    stop_reason: Option<StopReason>,
}

impl Cmaes {
    /// Validates the options and sets up the initial distribution.
    pub fn new(options: &CmaesOptions) -> Result<Self, OptimError> {
        let n = options.x0.len();
        let lower = options
            .lower
            .clone()
            .unwrap_or_else(|| vec![f64::NEG_INFINITY; n]);
        let upper = options
            .upper
            .clone()
            .unwrap_or_else(|| vec![f64::INFINITY; n]);
        BoxProblem::new(&options.x0, &lower, &upper).validate(BoundsRule::Ordered)?;
        let sigma0 = match options.sigma0.len() {
            1 => vec![options.sigma0[0]; n],
            len if len == n => options.sigma0.clone(),
            got => {
                return Err(OptimError::LengthMismatch {
                    what: "sigma0",
                    expected: n,
                    got,
                });
            }
        };
        if let Some((index, &value)) = sigma0
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v > 0.0))
        {
            return Err(OptimError::InvalidSigma { index, value });
        }
        let lambda = options.lambda.unwrap_or_else(|| default_population_size(n));
        setting::check("lambda", lambda as f64, lambda >= 2, "at least 2")?;
        if let Some(m) = options.max_iterations {
            setting::at_least_one("max_iterations", m)?;
        }
        if let Some(m) = options.max_evaluations {
            setting::at_least_one("max_evaluations", m)?;
        }
        setting::non_negative("tol_fun", options.tol_fun)?;
        if let Some(t) = options.tol_x {
            setting::non_negative("tol_x", t)?;
        }
        if let Some(t) = options.target {
            setting::check("target", t, !t.is_nan(), "a number (not NaN)")?;
        }

        let nf = n as f64;
        // Default strategy parameters of the tutorial (Table 1).
        let mu = lambda / 2;
        let raw: Vec<f64> = (1..=mu)
            .map(|i| ((lambda as f64 + 1.0) / 2.0).ln() - (i as f64).ln())
            .collect();
        let sum: f64 = raw.iter().sum();
        let weights: Vec<f64> = raw.iter().map(|w| w / sum).collect();
        let mu_eff = 1.0 / weights.iter().map(|w| w * w).sum::<f64>();
        let c_sigma = (mu_eff + 2.0) / (nf + mu_eff + 5.0);
        let d_sigma = 1.0 + 2.0 * (((mu_eff - 1.0) / (nf + 1.0)).sqrt() - 1.0).max(0.0) + c_sigma;
        let c_c = (4.0 + mu_eff / nf) / (nf + 4.0 + 2.0 * mu_eff / nf);
        let c_1 = 2.0 / ((nf + 1.3).powi(2) + mu_eff);
        let c_mu = (1.0 - c_1)
            .min(2.0 * (mu_eff - 2.0 + 1.0 / mu_eff) / ((nf + 2.0).powi(2) + mu_eff))
            .max(0.0);
        let chi_n = nf.sqrt() * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (21.0 * nf * nf));
        // Refresh B and D every lambda / ((c_1 + c_mu) n 10) generations: C
        // changes little in between, and this keeps the cost O(n^2) per sample.
        let eigen_gap = lambda as f64 / ((c_1 + c_mu) * nf * 10.0);

        let sigma = sigma0.iter().copied().fold(0.0, f64::max);
        let d: Vec<f64> = sigma0.iter().map(|s| s / sigma).collect();
        let mut c = vec![0.0; n * n];
        let mut b = vec![0.0; n * n];
        for i in 0..n {
            c[i * n + i] = d[i] * d[i];
            b[i * n + i] = 1.0;
        }
        let mean: Vec<f64> = options
            .x0
            .iter()
            .zip(lower.iter().zip(&upper))
            .map(|(&x, (&l, &u))| project(x, l, u))
            .collect();
        let bounded = lower
            .iter()
            .zip(&upper)
            .any(|(l, u)| l.is_finite() || u.is_finite());
        let max_iterations = options.max_iterations.unwrap_or_else(|| {
            (1000.0 * (nf + 5.0).powi(2) / (lambda as f64).sqrt()).ceil() as usize
        });

        Ok(Self {
            n,
            lambda,
            weights,
            mu_eff,
            c_sigma,
            d_sigma,
            c_c,
            c_1,
            c_mu,
            chi_n,
            eigen_gap,
            best_x: mean.clone(),
            generation_best_x: mean.clone(),
            previous_mean: mean.clone(),
            mean,
            sigma,
            sigma0: sigma,
            c,
            b,
            d,
            eigen_iteration: 0,
            p_sigma: vec![0.0; n],
            p_c: vec![0.0; n],
            lower,
            upper,
            bounded,
            penalty: BoundPenalty {
                gamma: vec![0.0; n],
                initialised: false,
                iqr_history: VecDeque::new(),
                history_len: 20 + (3 * n).div_ceil(lambda),
            },
            rng: ChaCha8Rng::seed_from_u64(options.seed),
            pending: None,
            iterations: 0,
            evaluations: 0,
            best_f: f64::INFINITY,
            generation_best_f: f64::INFINITY,
            evaluated_any: false,
            best_history: VecDeque::new(),
            best_history_len: 10 + (30 * n).div_ceil(lambda),
            max_iterations,
            max_evaluations: options.max_evaluations,
            tol_fun: options.tol_fun,
            tol_x: options.tol_x.unwrap_or(1e-11 * sigma),
            target: options.target,
            stop_reason: None,
        })
    }

    /// Search-space dimension.
    pub fn dimension(&self) -> usize {
        self.n
    }

    /// Population size.
    pub fn lambda(&self) -> usize {
        self.lambda
    }

    /// Current distribution mean.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Current global step size.
    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    /// Completed generations.
    pub fn iterations(&self) -> usize {
        self.iterations
    }

    /// Objective evaluations reported through `tell`.
    pub fn evaluations(&self) -> usize {
        self.evaluations
    }

    /// Best evaluated point and its value (see [`CmaesResult::best`]).
    pub fn best(&self) -> (&[f64], f64) {
        (&self.best_x, self.best_f)
    }

    /// `Some` once a termination criterion is met. Advisory: `ask` and
    /// `tell` keep working.
    pub fn stop_reason(&self) -> Option<StopReason> {
        self.stop_reason
    }

    /// Snapshot of the current state.
    pub fn result(&self) -> CmaesResult {
        CmaesResult {
            best: BestPoint {
                x: self.best_x.clone(),
                f: self.best_f,
            },
            generation_best_x: self.generation_best_x.clone(),
            generation_best_f: self.generation_best_f,
            evaluations: self.evaluations,
            iterations: self.iterations,
            mean: self.mean.clone(),
            mean_in_bounds: self
                .mean
                .iter()
                .zip(self.lower.iter().zip(&self.upper))
                .map(|(&m, (&lo, &hi))| project(m, lo, hi))
                .collect(),
            sigma: self.sigma,
            stop_reason: self.stop_reason,
        }
    }

    /// The `lambda` points to evaluate next, all inside the bounds. Until
    /// `tell` is called, further calls return the same population (they do
    /// not draw new samples).
    pub fn ask(&mut self) -> Vec<Vec<f64>> {
        if let Some(pending) = &self.pending {
            return pending.feasible.clone();
        }
        let n = self.n;
        let mut pending = Pending {
            z: Vec::with_capacity(self.lambda),
            y: Vec::with_capacity(self.lambda),
            feasible: Vec::with_capacity(self.lambda),
            excess_sq: Vec::with_capacity(self.lambda),
        };
        for _ in 0..self.lambda {
            let z: Vec<f64> = (0..n)
                .map(|_| StandardNormal.sample(&mut self.rng))
                .collect();
            let dz: Vec<f64> = z.iter().zip(&self.d).map(|(z, d)| z * d).collect();
            let y: Vec<f64> = (0..n)
                .map(|i| dot(&self.b[i * n..(i + 1) * n], &dz))
                .collect();
            let mut feasible = Vec::with_capacity(n);
            let mut excess_sq = Vec::with_capacity(n);
            for (i, y_i) in y.iter().enumerate() {
                let x = self.mean[i] + self.sigma * y_i;
                let p = project(x, self.lower[i], self.upper[i]);
                feasible.push(p);
                excess_sq.push((x - p) * (x - p));
            }
            pending.z.push(z);
            pending.y.push(y);
            pending.feasible.push(feasible);
            pending.excess_sq.push(excess_sq);
        }
        let out = pending.feasible.clone();
        self.pending = Some(pending);
        out
    }

    /// Reports the objective values of the population of the last `ask`, in
    /// the same order, and updates the distribution.
    pub fn tell(&mut self, fitness: &[f64]) -> Result<(), OptimError> {
        if fitness.len() != self.lambda {
            return Err(OptimError::LengthMismatch {
                what: "fitness",
                expected: self.lambda,
                got: fitness.len(),
            });
        }
        let pending = self.pending.take().ok_or(OptimError::NoPendingPopulation)?;
        self.iterations += 1;
        self.evaluations += self.lambda;

        for (x, &f) in pending.feasible.iter().zip(fitness) {
            if f.is_finite() && f < self.best_f {
                self.best_f = f;
                self.best_x.clone_from(x);
            } else if !self.evaluated_any && !self.best_f.is_finite() {
                self.best_x.clone_from(x);
            }
            self.evaluated_any = true;
        }
        let generation_best = fitness
            .iter()
            .enumerate()
            .filter(|(_, f)| f.is_finite())
            // `min_by` keeps the first of equal values, as a stable sort would rank them.
            .min_by(|a, b| a.1.total_cmp(b.1));
        let (k, f) = generation_best.map_or((0, f64::INFINITY), |(k, &f)| (k, f));
        self.generation_best_x.clone_from(&pending.feasible[k]);
        self.generation_best_f = f;

        // Ranking values: raw fitness plus the boundary penalty; every
        // non-finite value ranks worst.
        let mut ranked: Vec<f64> = fitness
            .iter()
            .map(|&f| if f.is_finite() { f } else { f64::INFINITY })
            .collect();
        if self.bounded {
            self.update_penalty_weights(fitness);
            let xi = self.penalty_scaling();
            for (r, excess) in ranked.iter_mut().zip(&pending.excess_sq) {
                let p: f64 = excess
                    .iter()
                    .zip(self.penalty.gamma.iter().zip(&xi))
                    .map(|(e, (g, x))| g * e / x)
                    .sum();
                *r += p;
                if !r.is_finite() {
                    *r = f64::INFINITY;
                }
            }
        }
        let mut order: Vec<usize> = (0..self.lambda).collect();
        // Stable, so ties (e.g. several NaNs) keep the candidate order.
        order.sort_by(|&a, &b| ranked[a].total_cmp(&ranked[b]));

        self.update_distribution(&pending, &order);

        self.best_history.push_back(ranked[order[0]]);
        if self.best_history.len() > self.best_history_len {
            self.best_history.pop_front();
        }
        if self.stop_reason.is_none() {
            self.stop_reason = self.check_termination(&ranked);
        }
        Ok(())
    }

    /// Mean, evolution paths, covariance and step-size update of the
    /// tutorial, from the candidates sorted best first.
    fn update_distribution(&mut self, pending: &Pending, order: &[usize]) {
        let n = self.n;
        let mut y_w = vec![0.0; n];
        let mut z_w = vec![0.0; n];
        for (w, &k) in self.weights.iter().zip(order) {
            for i in 0..n {
                y_w[i] += w * pending.y[k][i];
                z_w[i] += w * pending.z[k][i];
            }
        }
        self.previous_mean.clone_from(&self.mean);
        for (m, y) in self.mean.iter_mut().zip(&y_w) {
            *m += self.sigma * y;
        }

        // C^{-1/2} y_w = B D^-1 B^T B D z_w = B z_w with the B, D the
        // samples were drawn from, so no inverse is needed.
        let cs = (self.c_sigma * (2.0 - self.c_sigma) * self.mu_eff).sqrt();
        for i in 0..n {
            let bz = dot(&self.b[i * n..(i + 1) * n], &z_w);
            self.p_sigma[i] = (1.0 - self.c_sigma) * self.p_sigma[i] + cs * bz;
        }
        let ps_norm = norm(&self.p_sigma);
        let decay = 1.0 - (1.0 - self.c_sigma).powf(2.0 * self.iterations as f64);
        // Stall the rank-one update while p_sigma is long, so that C does
        // not grow too fast along p_c when sigma is too small.
        let h_sigma = ps_norm / decay.sqrt() < (1.4 + 2.0 / (n as f64 + 1.0)) * self.chi_n;
        let cc = (self.c_c * (2.0 - self.c_c) * self.mu_eff).sqrt();
        for (p, y) in self.p_c.iter_mut().zip(&y_w) {
            *p = (1.0 - self.c_c) * *p + if h_sigma { cc * y } else { 0.0 };
        }

        let delta_h = if h_sigma {
            0.0
        } else {
            self.c_c * (2.0 - self.c_c)
        };
        let old = 1.0 - self.c_1 - self.c_mu + self.c_1 * delta_h;
        for i in 0..n {
            for j in i..n {
                let rank_mu: f64 = self
                    .weights
                    .iter()
                    .zip(order)
                    .map(|(w, &k)| w * pending.y[k][i] * pending.y[k][j])
                    .sum();
                let v = old * self.c[i * n + j]
                    + self.c_1 * self.p_c[i] * self.p_c[j]
                    + self.c_mu * rank_mu;
                self.c[i * n + j] = v;
                self.c[j * n + i] = v;
            }
        }

        // Capped so that a single generation cannot blow sigma up.
        let exponent = (self.c_sigma / self.d_sigma) * (ps_norm / self.chi_n - 1.0);
        self.sigma *= exponent.min(1.0).exp();

        if (self.iterations - self.eigen_iteration) as f64 > self.eigen_gap
            && let Err(reason) = self.update_eigen()
        {
            self.stop_reason.get_or_insert(reason);
        }
    }

    /// Recomputes `B` and `D` from `C`.
    fn update_eigen(&mut self) -> Result<(), StopReason> {
        let n = self.n;
        self.eigen_iteration = self.iterations;
        if self.c.iter().any(|v| !v.is_finite()) {
            return Err(StopReason::NumericalFailure);
        }
        let c = Mat::from_fn(n, n, |i, j| self.c[i * n + j]);
        let eig = c
            .self_adjoint_eigen(Side::Lower)
            .map_err(|_| StopReason::NumericalFailure)?;
        let u = eig.U();
        let s = eig.S().column_vector();
        let max_ev = (0..n).map(|i| s[i]).fold(f64::NEG_INFINITY, f64::max);
        if !(max_ev.is_finite() && max_ev > 0.0) {
            return Err(StopReason::NumericalFailure);
        }
        // Rounding can leave tiny negative eigenvalues; keep D usable and let
        // the condition check stop the run.
        let floor = max_ev / MAX_CONDITION;
        let mut ill_conditioned = false;
        for j in 0..n {
            let ev = s[j];
            if ev.is_nan() || ev < floor {
                ill_conditioned = true;
            }
            self.d[j] = ev.max(floor).sqrt();
            for i in 0..n {
                self.b[i * n + j] = u[(i, j)];
            }
        }
        if ill_conditioned {
            return Err(StopReason::ConditionCov);
        }
        Ok(())
    }

    /// Boundary-handling weights (Hansen et al. 2009): initialised from the
    /// fitness spread when the mean first leaves the box, increased while
    /// the mean is far outside in a coordinate.
    fn update_penalty_weights(&mut self, fitness: &[f64]) {
        let n = self.n;
        if let Some(iqr) = interquartile_range(fitness) {
            let hist = &mut self.penalty.iqr_history;
            hist.push_back(iqr);
            if hist.len() > self.penalty.history_len {
                hist.pop_front();
            }
        }
        let outside: Vec<f64> = (0..n)
            .map(|i| (self.mean[i] - project(self.mean[i], self.lower[i], self.upper[i])).abs())
            .collect();
        if !self.penalty.initialised {
            if outside.iter().all(|&o| o == 0.0) {
                return;
            }
            let mean_var = (0..n).map(|i| self.c[i * n + i]).sum::<f64>() / n as f64;
            let spread = median_positive(&self.penalty.iqr_history).unwrap_or(1.0);
            // A raw sample one standard deviation outside then costs about
            // twice the typical fitness spread of a population.
            let gamma = 2.0 * spread / (self.sigma * self.sigma * mean_var);
            if gamma.is_finite() && gamma > 0.0 {
                self.penalty.gamma.fill(gamma);
                self.penalty.initialised = true;
            }
            return;
        }
        let nf = n as f64;
        let threshold_factor = 3.0 * (nf.sqrt() / self.mu_eff).max(1.0);
        let growth = 1.1_f64.powf((self.mu_eff / (10.0 * nf)).max(1.0));
        for (i, &out) in outside.iter().enumerate() {
            let std_i = self.sigma * self.c[i * n + i].sqrt();
            let feasible = project(self.mean[i], self.lower[i], self.upper[i]);
            // Only while the mean is still moving away from the box: once it
            // heads back the current weight suffices.
            let receding = (self.mean[i] - feasible) * (self.mean[i] - self.previous_mean[i]) > 0.0;
            if receding && out > threshold_factor * std_i {
                let g = self.penalty.gamma[i] * growth;
                if g.is_finite() {
                    self.penalty.gamma[i] = g;
                }
            }
        }
    }

    /// `xi_i = exp(0.9 (ln C_ii - mean_j ln C_jj))`: penalises a coordinate
    /// with a large variance less, so that the penalty does not depend on
    /// the scaling of the coordinates.
    fn penalty_scaling(&self) -> Vec<f64> {
        let n = self.n;
        let logs: Vec<f64> = (0..n).map(|i| self.c[i * n + i].ln()).collect();
        let mean_log = logs.iter().sum::<f64>() / n as f64;
        logs.iter()
            .map(|l| {
                let xi = (0.9 * (l - mean_log)).exp();
                if xi.is_finite() && xi > 0.0 { xi } else { 1.0 }
            })
            .collect()
    }

    fn check_termination(&self, ranked: &[f64]) -> Option<StopReason> {
        let n = self.n;
        if self.target.is_some_and(|t| self.best_f <= t) {
            return Some(StopReason::TargetReached);
        }
        if self.best_history.len() >= self.best_history_len {
            let (lo, hi) = self
                .best_history
                .iter()
                .chain(ranked)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v), hi.max(v))
                });
            if hi - lo < self.tol_fun {
                return Some(StopReason::TolFun);
            }
        }
        if (0..n).all(|i| {
            self.sigma * self.c[i * n + i].sqrt() < self.tol_x
                && self.sigma * self.p_c[i].abs() < self.tol_x
        }) {
            return Some(StopReason::TolX);
        }
        let max_d = self.d.iter().copied().fold(0.0, f64::max);
        if !(self.sigma.is_finite() && self.mean.iter().all(|m| m.is_finite())) {
            return Some(StopReason::NumericalFailure);
        }
        if self.sigma * max_d > TOL_UP_SIGMA * self.sigma0 {
            return Some(StopReason::TolUpSigma);
        }
        let axis = self.iterations % n;
        let step = 0.1 * self.sigma * self.d[axis];
        if (0..n).all(|i| self.mean[i] + step * self.b[i * n + axis] == self.mean[i]) {
            return Some(StopReason::NoEffectAxis);
        }
        if (0..n)
            .any(|i| self.mean[i] + 0.2 * self.sigma * self.c[i * n + i].sqrt() == self.mean[i])
        {
            return Some(StopReason::NoEffectCoord);
        }
        if self.max_evaluations.is_some_and(|m| self.evaluations >= m) {
            return Some(StopReason::MaxEvaluations);
        }
        if self.iterations >= self.max_iterations {
            return Some(StopReason::MaxIterations);
        }
        None
    }
}

/// Minimises `f` with CMA-ES, evaluating each generation on
/// `options.threads` scoped threads (each evaluation runs on one thread).
///
/// All randomness is drawn by `ask` on the calling thread and values are
/// collected by candidate index, so the result is bit-identical for every
/// thread count. A panic in `f` is propagated.
pub fn minimize<F>(f: F, options: &CmaesOptions) -> Result<CmaesResult, OptimError>
where
    F: Fn(&[f64]) -> f64 + Sync,
{
    minimize_with_cost(f, |_| 0.0, options)
}

/// As [`minimize`], with `cost(x)` a guess of how long `f(x)` takes: each generation is handed
/// to the threads longest first, so they finish together. Only the wall time depends on it.
pub fn minimize_with_cost<F, C>(
    f: F,
    cost: C,
    options: &CmaesOptions,
) -> Result<CmaesResult, OptimError>
where
    F: Fn(&[f64]) -> f64 + Sync,
    C: Fn(&[f64]) -> f64,
{
    let mut es = Cmaes::new(options)?;
    let threads = crate::parallel::resolve_threads(options.threads).min(es.lambda());
    while es.stop_reason().is_none() {
        let candidates = es.ask();
        let fitness =
            crate::parallel::map_longest_first(threads, &candidates, |x| cost(x), |x| f(x));
        es.tell(&fitness)?;
    }
    Ok(es.result())
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// Interquartile range of the finite values (linear interpolation between
/// order statistics); `None` with fewer than two finite values.
fn interquartile_range(values: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.len() < 2 {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let quantile = |p: f64| {
        let pos = p * (v.len() - 1) as f64;
        let lo = pos.floor() as usize;
        let hi = pos.ceil() as usize;
        v[lo] + (pos - lo as f64) * (v[hi] - v[lo])
    };
    let iqr = quantile(0.75) - quantile(0.25);
    iqr.is_finite().then_some(iqr)
}

/// Median of the positive entries, so that flat generations do not zero the
/// penalty weights.
fn median_positive(values: &VecDeque<f64>) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| *x > 0.0).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    })
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use proptest::prelude::*;

    use super::*;

    const N: usize = 12;

    fn sphere(x: &[f64]) -> f64 {
        x.iter().map(|v| v * v).sum()
    }

    /// Axis-parallel ellipsoid with condition number 1e6.
    fn ellipsoid(x: &[f64]) -> f64 {
        let n = x.len();
        x.iter()
            .enumerate()
            .map(|(i, v)| 1e6_f64.powf(i as f64 / (n - 1) as f64) * v * v)
            .sum()
    }

    fn rosenbrock(x: &[f64]) -> f64 {
        x.windows(2)
            .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
            .sum()
    }

    fn opts(x0: f64, sigma0: f64, seed: u64) -> CmaesOptions {
        CmaesOptions {
            seed,
            threads: 1,
            ..CmaesOptions::new(vec![x0; N], vec![sigma0])
        }
    }

    fn boxed(o: CmaesOptions, lower: f64, upper: f64) -> CmaesOptions {
        let n = o.x0.len();
        CmaesOptions {
            lower: Some(vec![lower; n]),
            upper: Some(vec![upper; n]),
            ..o
        }
    }

    fn assert_inside(x: &[f64], o: &CmaesOptions) {
        for (i, v) in x.iter().enumerate() {
            let l = o.lower.as_ref().map_or(f64::NEG_INFINITY, |l| l[i]);
            let u = o.upper.as_ref().map_or(f64::INFINITY, |u| u[i]);
            assert!(l <= *v && *v <= u, "x[{i}] = {v} outside [{l}, {u}]");
        }
    }

    fn same_bits(a: &CmaesResult, b: &CmaesResult) -> bool {
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        bits(&a.best.x) == bits(&b.best.x)
            && a.best.f.to_bits() == b.best.f.to_bits()
            && bits(&a.generation_best_x) == bits(&b.generation_best_x)
            && bits(&a.mean) == bits(&b.mean)
            && a.sigma.to_bits() == b.sigma.to_bits()
            && a.evaluations == b.evaluations
            && a.iterations == b.iterations
            && a.stop_reason == b.stop_reason
    }

    // Budgets: with the default lambda = 11 in 12-D, Hansen's tutorial and
    // our runs need about 2e3 evaluations on the sphere and 8e3 on the
    // ellipsoid and on Rosenbrock to reach 1e-10.
    /// Runs `f` from three seeds with `budget` evaluations each and checks that every run got
    /// below `tol`.
    fn converges(
        f: fn(&[f64]) -> f64,
        budget: usize,
        x0: f64,
        sigma0: f64,
        tol: f64,
    ) -> Vec<CmaesResult> {
        (0..3)
            .map(|seed| {
                let o = CmaesOptions {
                    max_evaluations: Some(budget),
                    ..opts(x0, sigma0, seed)
                };
                let r = minimize(f, &o).expect("valid options");
                assert!(r.best.f < tol, "seed {seed}: {r:?}");
                r
            })
            .collect()
    }

    #[test]
    fn sphere_converges() {
        for r in converges(sphere, 5_000, 3.0, 2.0, 1e-8) {
            assert_ne!(r.stop_reason, Some(StopReason::MaxEvaluations), "{r:?}");
            assert!(r.best.x.iter().all(|v| v.abs() < 1e-4), "{r:?}");
        }
    }

    #[test]
    fn ellipsoid_converges() {
        for r in converges(ellipsoid, 30_000, 3.0, 2.0, 1e-8) {
            assert_ne!(r.stop_reason, Some(StopReason::MaxEvaluations), "{r:?}");
        }
    }

    #[test]
    fn rosenbrock_converges() {
        for r in converges(rosenbrock, 100_000, 0.0, 0.5, 1e-6) {
            assert!(r.best.x.iter().all(|v| (v - 1.0).abs() < 1e-2), "{r:?}");
        }
    }

    #[test]
    fn target_stops_early() {
        let o = CmaesOptions {
            target: Some(1e-3),
            ..opts(3.0, 2.0, 0)
        };
        let r = minimize(sphere, &o).expect("valid options");
        assert_eq!(r.stop_reason, Some(StopReason::TargetReached));
        assert!(r.best.f <= 1e-3 && r.best.f > 1e-8, "{r:?}");
    }

    /// Sphere centred outside the box in every coordinate: the optimum is
    /// the box corner nearest to the centre.
    #[test]
    fn optimum_on_bounds_is_reached() {
        let centre: Vec<f64> = (0..N)
            .map(|i| if i % 2 == 0 { 2.0 } else { -3.0 })
            .collect();
        let optimum: Vec<f64> = centre.iter().map(|c| c.clamp(-1.0, 1.0)).collect();
        let f_star: f64 = centre
            .iter()
            .zip(&optimum)
            .map(|(c, o)| (c - o).powi(2))
            .sum();
        let f = |x: &[f64]| {
            x.iter()
                .zip(&centre)
                .map(|(v, c)| (v - c).powi(2))
                .sum::<f64>()
        };
        for seed in 0..3 {
            let o = boxed(opts(0.0, 0.5, seed), -1.0, 1.0);
            let r = minimize(f, &o).expect("valid options");
            assert_inside(&r.best.x, &o);
            for (v, opt) in r.best.x.iter().zip(&optimum) {
                assert!((v - opt).abs() < 1e-6, "seed {seed}: {r:?}");
            }
            assert!(r.best.f - f_star < 1e-10, "seed {seed}: {r:?}");
        }
    }

    /// Some coordinates at a bound (one with a tiny gradient there), some
    /// inside: the penalty must not stall the interior coordinates.
    #[test]
    fn mixed_bound_and_interior_optimum() {
        let centre: Vec<f64> = (0..N).map(|i| [2.0, -3.0, 0.5, 1.001][i % 4]).collect();
        let optimum: Vec<f64> = centre.iter().map(|c| c.clamp(-1.0, 1.0)).collect();
        let f = |x: &[f64]| {
            x.iter()
                .zip(&centre)
                .map(|(v, c)| (v - c).powi(2))
                .sum::<f64>()
        };
        for (seed, x0, sigma0) in [(0, 0.0, 0.5), (1, 0.9, 2.0), (2, -5.0, 3.0)] {
            let o = boxed(opts(x0, sigma0, seed), -1.0, 1.0);
            let r = minimize(f, &o).expect("valid options");
            assert_inside(&r.best.x, &o);
            for (i, (v, opt)) in r.best.x.iter().zip(&optimum).enumerate() {
                let tol = if i % 4 == 2 { 2e-6 } else { 1e-6 };
                assert!((v - opt).abs() < tol, "seed {seed} x[{i}]: {r:?}");
            }
        }
    }

    #[test]
    fn one_sided_bounds() {
        // Lower bound 1 on even coordinates, unbounded above: optimum at
        // (1, 0, 1, 0, ...).
        let lower: Vec<f64> = (0..N)
            .map(|i| if i % 2 == 0 { 1.0 } else { f64::NEG_INFINITY })
            .collect();
        let o = CmaesOptions {
            lower: Some(lower.clone()),
            ..opts(3.0, 1.0, 7)
        };
        let r = minimize(sphere, &o).expect("valid options");
        assert_inside(&r.best.x, &o);
        for (i, v) in r.best.x.iter().enumerate() {
            let opt = if i % 2 == 0 { 1.0 } else { 0.0 };
            assert!((v - opt).abs() < 1e-6, "x[{i}]: {r:?}");
        }
    }

    #[test]
    fn x0_outside_bounds_is_repaired() {
        let o = boxed(opts(5.0, 1.0, 0), -1.0, 1.0);
        let mut es = Cmaes::new(&o).expect("x0 is repaired, not rejected");
        assert!(es.mean().iter().all(|&m| m == 1.0));
        for x in es.ask() {
            assert_inside(&x, &o);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// Whatever the bounds, start and step size, every point handed out
        /// for evaluation is feasible.
        #[test]
        fn asked_points_are_feasible(
            seed in any::<u64>(),
            lo in -10.0..10.0_f64,
            width in 1e-6..5.0_f64,
            x0 in -50.0..50.0_f64,
            sigma0 in 1e-3..1e3_f64,
        ) {
            let o = CmaesOptions {
                seed,
                lower: Some(vec![lo; 3]),
                upper: Some(vec![lo + width; 3]),
                ..CmaesOptions::new(vec![x0, -x0, 0.0], vec![sigma0])
            };
            let mut es = Cmaes::new(&o).expect("valid options");
            for _ in 0..20 {
                let xs = es.ask();
                for x in &xs {
                    for v in x {
                        prop_assert!(lo <= *v && *v <= lo + width);
                    }
                }
                // A slope pushing the mean out of the box.
                let fit: Vec<f64> = xs.iter().map(|x| -x[0] - x[1]).collect();
                es.tell(&fit).expect("lambda values");
            }
            let (best, _) = es.best();
            prop_assert!(best.iter().all(|v| lo <= *v && *v <= lo + width));
        }
    }

    #[test]
    fn same_seed_gives_identical_results() {
        let o = boxed(
            CmaesOptions {
                max_iterations: Some(300),
                ..opts(0.0, 0.5, 42)
            },
            -2.0,
            0.8,
        );
        let a = minimize(rosenbrock, &o).expect("valid options");
        let b = minimize(rosenbrock, &o).expect("valid options");
        assert!(same_bits(&a, &b), "{a:?}\n{b:?}");
        let c = minimize(rosenbrock, &CmaesOptions { seed: 43, ..o }).expect("valid options");
        assert!(!same_bits(&a, &c), "the seed must matter");
    }

    #[test]
    fn thread_count_does_not_change_the_result() {
        // Uneven evaluation costs make the workers finish out of order.
        let f = |x: &[f64]| {
            let spins = (x[0].abs() * 1e4) as usize % 2000;
            let mut acc = 0.0;
            for k in 0..spins {
                acc += std::hint::black_box(k as f64) * 0.0;
            }
            rosenbrock(x) + acc
        };
        let base = boxed(
            CmaesOptions {
                lambda: Some(25),
                max_iterations: Some(60),
                ..opts(0.0, 0.5, 5)
            },
            -2.0,
            0.8,
        );
        let one = minimize(
            f,
            &CmaesOptions {
                threads: 1,
                ..base.clone()
            },
        )
        .expect("valid");
        let four = minimize(
            f,
            &CmaesOptions {
                threads: 4,
                ..base.clone()
            },
        )
        .expect("valid");
        let all = minimize(f, &CmaesOptions { threads: 0, ..base }).expect("valid");
        assert!(same_bits(&one, &four), "{one:?}\n{four:?}");
        assert!(same_bits(&one, &all), "{one:?}\n{all:?}");
    }

    #[test]
    fn non_finite_values_are_survived() {
        // NaN, +inf and -inf on parts of the space; the optimum is in the
        // finite part.
        let f = |x: &[f64]| {
            if x[0] > 1.0 {
                f64::NAN
            } else if x[1] < -1.0 {
                f64::INFINITY
            } else if x[2] > 2.0 {
                f64::NEG_INFINITY
            } else {
                sphere(x)
            }
        };
        let r = minimize(f, &opts(0.5, 2.0, 3)).expect("valid options");
        assert!(r.best.f.is_finite() && r.best.f < 1e-8, "{r:?}");

        let o = boxed(
            CmaesOptions {
                max_iterations: Some(50),
                threads: 3,
                ..opts(0.5, 2.0, 3)
            },
            -1.0,
            1.0,
        );
        let r = minimize(|_: &[f64]| f64::NAN, &o).expect("valid options");
        assert_eq!(r.stop_reason, Some(StopReason::MaxIterations));
        assert_eq!(r.best.f, f64::INFINITY);
        assert_inside(&r.best.x, &o);
        assert!(r.sigma.is_finite() && r.mean.iter().all(|m| m.is_finite()));
    }

    #[test]
    fn the_last_generation_best_is_its_lowest_finite_raw_value() {
        let o = boxed(
            CmaesOptions {
                lambda: Some(5),
                ..opts(0.5, 2.0, 2)
            },
            -1.0,
            1.0,
        );
        let mut es = Cmaes::new(&o).expect("valid options");
        let first = es.ask();
        es.tell(&[3.0, f64::NAN, 1.0, 1.0, f64::NEG_INFINITY])
            .unwrap();
        let r = es.result();
        // Ties go to the earlier candidate; non-finite values never count.
        assert_eq!(
            (r.generation_best_x.as_slice(), r.generation_best_f),
            (first[2].as_slice(), 1.0)
        );
        assert_eq!(r.best.f, 1.0);
        assert_inside(&r.mean_in_bounds, &o);
        for (p, m) in r.mean_in_bounds.iter().zip(&r.mean) {
            assert_eq!(*p, m.clamp(-1.0, 1.0));
        }

        let second = es.ask();
        es.tell(&[5.0, 4.0, f64::INFINITY, 6.0, 4.5]).unwrap();
        let r = es.result();
        // The generation's best, not the best ever.
        assert_eq!(
            (r.generation_best_x.as_slice(), r.generation_best_f),
            (second[1].as_slice(), 4.0)
        );
        assert_eq!((r.best.x.as_slice(), r.best.f), (first[2].as_slice(), 1.0));

        let third = es.ask();
        es.tell(&[f64::NAN; 5]).unwrap();
        let r = es.result();
        assert_eq!(
            (r.generation_best_x.as_slice(), r.generation_best_f),
            (third[0].as_slice(), f64::INFINITY)
        );
        assert_eq!(r.best.f, 1.0);
    }

    #[test]
    fn divergence_is_detected() {
        // Unbounded below: sigma grows until TolUpSigma.
        let r = minimize(|x: &[f64]| x[0], &opts(0.0, 1.0, 0)).expect("valid options");
        assert_eq!(r.stop_reason, Some(StopReason::TolUpSigma), "{r:?}");
    }

    #[test]
    fn bad_options_are_rejected() {
        let good = || CmaesOptions::new(vec![0.0; 3], vec![1.0; 3]);
        let err = |o: CmaesOptions| Cmaes::new(&o).err();
        assert!(Cmaes::new(&good()).is_ok());
        assert_eq!(
            err(CmaesOptions::new(vec![], vec![1.0])),
            Some(OptimError::EmptyDimension)
        );
        assert!(matches!(
            err(CmaesOptions {
                sigma0: vec![1.0; 2],
                ..good()
            }),
            Some(OptimError::LengthMismatch {
                what: "sigma0",
                expected: 3,
                got: 2
            })
        ));
        assert!(matches!(
            err(CmaesOptions {
                x0: vec![0.0, f64::NAN, 0.0],
                ..good()
            }),
            Some(OptimError::NonFiniteX0 { index: 1, .. })
        ));
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                err(CmaesOptions {
                    sigma0: vec![1.0, 1.0, bad],
                    ..good()
                }),
                Some(OptimError::InvalidSigma { index: 2, .. })
            ));
        }
        assert!(matches!(
            err(CmaesOptions {
                lower: Some(vec![0.0; 4]),
                ..good()
            }),
            Some(OptimError::LengthMismatch { what: "lower", .. })
        ));
        assert!(matches!(
            err(CmaesOptions {
                upper: Some(vec![0.0; 2]),
                ..good()
            }),
            Some(OptimError::LengthMismatch { what: "upper", .. })
        ));
        for (l, u) in [
            (1.0, 1.0),
            (2.0, 1.0),
            (f64::NAN, 1.0),
            (f64::INFINITY, f64::INFINITY),
        ] {
            assert!(matches!(
                err(CmaesOptions {
                    lower: Some(vec![-1.0, l, -1.0]),
                    upper: Some(vec![1.0, u, 1.0]),
                    ..good()
                }),
                Some(OptimError::InvalidBounds { index: 1, .. })
            ));
        }
        assert_eq!(
            err(CmaesOptions {
                lambda: Some(1),
                ..good()
            }),
            Some(OptimError::InvalidSetting {
                name: "lambda",
                value: 1.0,
                expected: "at least 2"
            })
        );
        assert_eq!(
            err(CmaesOptions {
                max_iterations: Some(0),
                ..good()
            }),
            Some(OptimError::InvalidSetting {
                name: "max_iterations",
                value: 0.0,
                expected: "at least 1"
            })
        );
        assert_eq!(
            err(CmaesOptions {
                max_evaluations: Some(0),
                ..good()
            }),
            Some(OptimError::InvalidSetting {
                name: "max_evaluations",
                value: 0.0,
                expected: "at least 1"
            })
        );
        assert!(matches!(
            err(CmaesOptions {
                tol_fun: -1.0,
                ..good()
            }),
            Some(OptimError::InvalidSetting {
                name: "tol_fun",
                ..
            })
        ));
        assert!(matches!(
            err(CmaesOptions {
                tol_x: Some(f64::NAN),
                ..good()
            }),
            Some(OptimError::InvalidSetting { name: "tol_x", .. })
        ));
        assert!(matches!(
            err(CmaesOptions {
                target: Some(f64::NAN),
                ..good()
            }),
            Some(OptimError::InvalidSetting { name: "target", .. })
        ));
        // minimize reports the same errors instead of panicking.
        assert_eq!(
            minimize(sphere, &CmaesOptions::new(vec![], vec![1.0])).err(),
            Some(OptimError::EmptyDimension)
        );
    }

    #[test]
    fn ask_tell_misuse_is_an_error() {
        let mut es = Cmaes::new(&opts(0.0, 1.0, 0)).expect("valid options");
        assert_eq!(es.tell(&[0.0; 11]), Err(OptimError::NoPendingPopulation));
        let a = es.ask();
        assert_eq!(a.len(), es.lambda());
        assert_eq!(es.ask(), a, "ask without tell returns the same population");
        assert!(matches!(
            es.tell(&[0.0; 3]),
            Err(OptimError::LengthMismatch {
                what: "fitness",
                ..
            })
        ));
        // The population is still pending after a rejected tell.
        let fit: Vec<f64> = a.iter().map(|x| sphere(x)).collect();
        assert_eq!(es.tell(&fit), Ok(()));
        assert_eq!((es.iterations(), es.evaluations()), (1, 11));
        assert_ne!(es.ask(), a);
    }

    /// The paper's setting: 4 waypoints x (3, 3, 4) m, lambda = 25, 45
    /// iterations.
    #[test]
    fn evaluations_are_counted() {
        let counter = AtomicUsize::new(0);
        let sigma0: Vec<f64> = (0..N).map(|i| [3.0, 3.0, 4.0][i % 3]).collect();
        let o = CmaesOptions {
            lambda: Some(25),
            max_iterations: Some(45),
            threads: 4,
            ..CmaesOptions::new(vec![10.0; N], sigma0)
        };
        let r = minimize(
            |x: &[f64]| {
                counter.fetch_add(1, Ordering::Relaxed);
                sphere(x)
            },
            &o,
        )
        .expect("valid options");
        assert_eq!(r.stop_reason, Some(StopReason::MaxIterations));
        assert_eq!(r.iterations, 45);
        assert_eq!(r.evaluations, 25 * 45);
        assert_eq!(counter.load(Ordering::Relaxed), 25 * 45);

        // The evaluation budget is checked per generation.
        for (budget, spent) in [(100, 100), (101, 125)] {
            let r = minimize(
                sphere,
                &CmaesOptions {
                    max_iterations: None,
                    max_evaluations: Some(budget),
                    ..o.clone()
                },
            )
            .expect("valid options");
            assert_eq!(r.stop_reason, Some(StopReason::MaxEvaluations));
            assert_eq!(r.evaluations, spent);
            assert_eq!(r.iterations * 25, spent);
        }
    }

    /// sigma = max(sigma0), C0 = diag((sigma0 / sigma)^2): the first
    /// population has the per-coordinate standard deviations sigma0.
    #[test]
    fn initial_distribution_matches_sigma0() {
        let sigma0 = [3.0, 3.0, 4.0, 0.5];
        let o = CmaesOptions {
            lambda: Some(20_000),
            ..CmaesOptions::new(vec![1.0; 4], sigma0.to_vec())
        };
        let mut es = Cmaes::new(&o).expect("valid options");
        assert_eq!(es.sigma(), 4.0);
        let xs = es.ask();
        for (i, s) in sigma0.iter().enumerate() {
            let var = xs.iter().map(|x| (x[i] - 1.0).powi(2)).sum::<f64>() / xs.len() as f64;
            assert!(
                (var.sqrt() / s - 1.0).abs() < 0.03,
                "coordinate {i}: {}",
                var.sqrt()
            );
        }
    }

    #[test]
    fn default_strategy_parameters() {
        assert_eq!(default_population_size(12), 11);
        assert_eq!(default_population_size(1), 4);
        let es = Cmaes::new(&opts(0.0, 1.0, 0)).expect("valid options");
        assert_eq!(es.lambda(), 11);
        assert_eq!(es.weights.len(), 5);
        assert!((es.weights.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert!(es.weights.windows(2).all(|w| w[0] > w[1] && w[1] > 0.0));
        // mu_eff for lambda = 11 (mu = 5): 4.171^2 / 5.095 = 3.415.
        assert!((es.mu_eff - 3.415).abs() < 1e-3, "{}", es.mu_eff);
        assert!(es.c_1 + es.c_mu <= 1.0);
        assert!(es.c_sigma < 1.0 && es.d_sigma >= 1.0 && es.c_c < 1.0);
    }
}
