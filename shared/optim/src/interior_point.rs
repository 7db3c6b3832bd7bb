//! A primal-dual interior-point (log-barrier) method for box-bounded minimisation,
//! `min f(x) s.t. lower < x < upper`, with finite-difference gradients and a dense BFGS
//! Hessian.
//!
//! Popovic et al. (IROS 2017) compare CMA-ES with MATLAB `fmincon`'s interior-point algorithm
//! (Byrd et al. 2006 step-wise method) set up with box bounds, finite-difference gradients and a
//! dense quasi-Newton Hessian. This module is a small method of that family, written for the
//! 12 waypoint coordinates of the planner:
//!
//! * **Barrier problem.** For a barrier parameter `mu > 0` it minimises
//!   `phi_mu(x) = f(x) - mu sum_i [ln(x_i - l_i) + ln(u_i - x_i)]` (terms of infinite bounds
//!   left out). The duals `z_l, z_u` of the bounds are kept as in Ipopt (Waechter & Biegler
//!   2006): the primal-dual Newton system, with the duals eliminated, is
//!   `(B + Sigma) dx = -grad phi_mu(x)`, `Sigma = diag(z_l / s_l + z_u / s_u)`, where `B`
//!   approximates the Hessian of `f` (the bounds are linear, so this is the Hessian of the
//!   Lagrangian) and `s_l = x - l`, `s_u = u - x`. The Hessian of the barrier problem is thus
//!   the dense BFGS matrix plus the exact barrier curvature: `B` need not relearn the barrier
//!   term each time `mu` falls, which is what a BFGS matrix of `phi_mu` itself would have to do.
//! * **Dense BFGS** of the gradient differences, started from the identity, scaled by
//!   `y'y / s'y` before the first update (Shanno & Phua) and damped (Powell) so that it stays
//!   positive definite even where `f` is not convex.
//! * **Finite differences**, forward (`fmincon`'s default) or central, step
//!   `h_i = step * max(|x_i|, 1)` (`fmincon`'s rule with `TypicalX = 1`), shrunk and turned so
//!   that every probe stays strictly inside the box.
//! * **Line search.** Backtracking (halving) with the Armijo condition on `phi_mu`, from the
//!   largest step that satisfies the fraction-to-boundary rule
//!   `s + alpha ds >= (1 - tau) s`, `tau = max(tau_min, 1 - mu)`. The duals take their own
//!   fraction-to-boundary step and are then kept within a factor `1e10` of `mu / s`.
//! * **Barrier update** (monotone, Fiacco-McCormick as in Ipopt): when the barrier problem's
//!   KKT error falls below `10 mu`, `mu <- max(mu_min, min(kappa mu, mu^1.5))` with
//!   `mu_min = tol / 10`. Each decrease is one outer iteration. The run has converged when the
//!   KKT error of the original problem (`mu = 0`) is below `tol * max(1, |grad f(x0)|_inf)`
//!   (relative, as `fmincon`'s `OptimalityTolerance`).
//!
//! # Choices
//!
//! * **Non-finite objective values.** The planner's objective returns `+inf` for trajectories
//!   that leave the flight volume. Any non-finite value (also NaN and `-inf`) counts as a failed
//!   trial: the line search halves the step, a finite-difference probe is retried on the other
//!   side of `x`, and a coordinate whose probes all fail gets a zero gradient component. A
//!   non-finite value at the (clamped) start point stops the run with
//!   [`StopReason::InfeasibleStart`]. Non-finite values never become the best point.
//! * **Hard budget.** `max_evaluations` is never exceeded: the run stops before the first
//!   evaluation beyond it, even in the middle of a finite-difference gradient.
//! * **Best evaluated point.** The result reports the best point among *all* evaluations
//!   (finite-difference probes included; they are interior points too) and, separately, the
//!   final iterate. `fmincon` returns the final iterate; the best point is never worse.
//! * **Start point** clamped strictly inside: by `start_margin * (u - l)` for a finite box
//!   side, by `start_margin * max(|bound|, 1)` for a one-sided bound.
//! * **Line-search failure** first resets `B` to the identity and retries; if the steepest
//!   barrier descent direction fails too (typically finite-difference noise near a minimum or a
//!   wall of `+inf` values) the run stops with [`StopReason::LineSearchFailed`].
//! * **Deterministic**: no random numbers; the same inputs give bit-identical results.

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

use crate::problem::{BestPoint, BoundsRule, BoxProblem, OptimError, setting};

/// Armijo sufficient-decrease constant.
const ARMIJO: f64 = 1e-4;
/// Dual safeguard factor `kappa_Sigma` of Ipopt.
const DUAL_SAFEGUARD: f64 = 1e10;
/// A barrier subproblem is solved well enough when its KKT error is below this times `mu`.
const BARRIER_TOL_FACTOR: f64 = 10.0;
/// Superlinear exponent of the barrier decrease.
const MU_EXPONENT: f64 = 1.5;
/// Dual scaling threshold `s_max` of Ipopt's KKT error.
const DUAL_SCALE_MAX: f64 = 100.0;

/// Finite-difference scheme of the gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FiniteDifference {
    /// `(f(x + h e_i) - f(x)) / h`: `n` evaluations per gradient.
    Forward,
    /// `(f(x + h e_i) - f(x - h e_i)) / 2h`: `2 n` evaluations per gradient, more accurate.
    Central,
}

/// Why the run stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// The KKT error of the original problem is at most `tol * max(1, |grad f(x0)|_inf)`.
    Converged,
    /// A step changed `x` by less than `step_tol` (relative) with `mu` at its minimum.
    StepTolerance,
    /// The next evaluation would exceed `max_evaluations`.
    MaxEvaluations,
    /// `max_iterations` quasi-Newton steps were taken.
    MaxIterations,
    /// No acceptable step along the quasi-Newton nor the steepest barrier descent direction.
    LineSearchFailed,
    /// The objective (or the analytic gradient) is not finite at the (clamped) start point.
    InfeasibleStart,
}

/// Options of an interior-point run. Build with [`InteriorPointOptions::new`] and override
/// fields with struct-update syntax.
#[derive(Debug, Clone, PartialEq)]
pub struct InteriorPointOptions {
    /// Start point; clamped strictly inside the box.
    pub x0: Vec<f64>,
    /// Lower bounds (`-inf` allowed).
    pub lower: Vec<f64>,
    /// Upper bounds (`+inf` allowed).
    pub upper: Vec<f64>,
    /// Hard limit on objective evaluations (line-search trials and finite-difference probes).
    /// Default 3000 (`fmincon`'s `MaxFunctionEvaluations` for interior-point).
    pub max_evaluations: usize,
    /// Limit on quasi-Newton steps. Default 1000 (`fmincon`'s `MaxIterations`).
    pub max_iterations: usize,
    /// Default [`FiniteDifference::Forward`] (as `fmincon`).
    pub finite_difference: FiniteDifference,
    /// Relative finite-difference step; `None` gives `sqrt(eps)` (forward) or `eps^(1/3)`
    /// (central), `fmincon`'s defaults.
    pub fd_step: Option<f64>,
    /// Initial barrier parameter. Default 0.1 (`fmincon`'s `InitBarrierParam`, Ipopt's
    /// `mu_init`).
    pub mu0: f64,
    /// Linear barrier decrease factor `kappa` in (0, 1). Default 0.2.
    pub mu_factor: f64,
    /// First-order optimality tolerance, relative as in `fmincon`: the run has converged when
    /// the KKT error is at most `tol * max(1, |grad f(x0)|_inf)`. Default 1e-6.
    pub tol: f64,
    /// Relative step tolerance. Default 1e-10 (`fmincon`'s `StepTolerance`).
    pub step_tol: f64,
    /// Minimum fraction-to-boundary factor `tau_min` in (0, 1). Default 0.995.
    pub fraction_to_boundary: f64,
    /// Margin of the start point from the bounds, as a fraction of the box width, in (0, 0.5).
    /// Default 0.01.
    pub start_margin: f64,
    /// Maximum step halvings per line search (at least 1). Default 20.
    pub max_backtracks: usize,
}

impl InteriorPointOptions {
    /// Options with the defaults above for the given start and box.
    pub fn new(x0: Vec<f64>, lower: Vec<f64>, upper: Vec<f64>) -> Self {
        Self {
            x0,
            lower,
            upper,
            max_evaluations: 3000,
            max_iterations: 1000,
            finite_difference: FiniteDifference::Forward,
            fd_step: None,
            mu0: 0.1,
            mu_factor: 0.2,
            tol: 1e-6,
            step_tol: 1e-10,
            fraction_to_boundary: 0.995,
            start_margin: 0.01,
            max_backtracks: 20,
        }
    }

    /// The start point and box.
    pub fn problem(&self) -> BoxProblem<'_> {
        BoxProblem::new(&self.x0, &self.lower, &self.upper)
    }

    /// Checks every field; the run itself never panics on options that pass.
    pub fn validate(&self) -> Result<(), OptimError> {
        self.problem().validate(BoundsRule::Ordered)?;
        setting::at_least_one("max_evaluations", self.max_evaluations)?;
        setting::at_least_one("max_iterations", self.max_iterations)?;
        if let Some(step) = self.fd_step {
            setting::check(
                "fd_step",
                step,
                step.is_finite() && step > 0.0 && step < 1.0,
                "finite and in (0, 1)",
            )?;
        }
        setting::positive("mu0", self.mu0)?;
        setting::open_unit("mu_factor", self.mu_factor)?;
        setting::positive("tol", self.tol)?;
        setting::non_negative("step_tol", self.step_tol)?;
        setting::open_unit("fraction_to_boundary", self.fraction_to_boundary)?;
        setting::check(
            "start_margin",
            self.start_margin,
            self.start_margin > 0.0 && self.start_margin < 0.5,
            "in (0, 0.5)",
        )?;
        setting::at_least_one("max_backtracks", self.max_backtracks)?;
        Ok(())
    }
}

/// The outcome of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct InteriorPointResult {
    /// Best evaluated point (strictly inside the box) and its value.
    pub best: BestPoint,
    /// Final iterate.
    pub x: Vec<f64>,
    /// Objective value at `x`.
    pub f: f64,
    /// Objective evaluations spent, at most `max_evaluations`.
    pub evaluations: usize,
    /// Analytic gradient evaluations ([`minimize_with_gradient`]); 0 with finite differences.
    pub gradient_evaluations: usize,
    /// Accepted quasi-Newton steps.
    pub iterations: usize,
    /// Outer iterations: decreases of the barrier parameter.
    pub barrier_updates: usize,
    /// Final barrier parameter.
    pub mu: f64,
    /// KKT error of the original problem (`mu = 0`) at the final iterate.
    pub optimality: f64,
    pub stop_reason: StopReason,
}

/// Minimises `f` over the open box with finite-difference gradients.
///
/// `f` is called sequentially, only at points strictly inside the box, at most
/// `options.max_evaluations` times. Errors only on invalid options.
pub fn minimize<F>(f: F, options: &InteriorPointOptions) -> Result<InteriorPointResult, OptimError>
where
    F: FnMut(&[f64]) -> f64,
{
    options.validate()?;
    let kind = options.finite_difference;
    let step = options.fd_step.unwrap_or(match kind {
        FiniteDifference::Forward => f64::EPSILON.sqrt(),
        FiniteDifference::Central => f64::EPSILON.cbrt(),
    });
    Ok(run(
        f,
        Gradient::<fn(&[f64], &mut [f64]) -> bool>::FiniteDifference { kind, step },
        options,
    ))
}

/// Minimises `f` over the open box with an analytic gradient: `gradient(x, g)` writes
/// `grad f(x)` into `g` and returns `false` if it is not available at `x` (the point is then
/// treated as a failed line-search trial). `options.finite_difference` and `fd_step` are
/// ignored; `max_evaluations` counts calls of `f` only.
pub fn minimize_with_gradient<F, G>(
    f: F,
    gradient: G,
    options: &InteriorPointOptions,
) -> Result<InteriorPointResult, OptimError>
where
    F: FnMut(&[f64]) -> f64,
    G: FnMut(&[f64], &mut [f64]) -> bool,
{
    options.validate()?;
    Ok(run(f, Gradient::Analytic(gradient), options))
}

enum Gradient<G> {
    FiniteDifference { kind: FiniteDifference, step: f64 },
    Analytic(G),
}

/// The budget ran out.
struct Exhausted;

/// Counts evaluations, enforces the budget and keeps the best point.
struct Evaluator<F> {
    f: F,
    evaluations: usize,
    gradient_evaluations: usize,
    max_evaluations: usize,
    best_x: Vec<f64>,
    best_f: f64,
}

impl<F: FnMut(&[f64]) -> f64> Evaluator<F> {
    /// `f(x)` with every non-finite value mapped to `+inf`.
    fn eval(&mut self, x: &[f64]) -> Result<f64, Exhausted> {
        if self.evaluations >= self.max_evaluations {
            return Err(Exhausted);
        }
        self.evaluations += 1;
        let v = (self.f)(x);
        let v = if v.is_finite() { v } else { f64::INFINITY };
        if v < self.best_f {
            self.best_f = v;
            self.best_x.copy_from_slice(x);
        }
        Ok(v)
    }
}

/// `-sum ln s` over the finite sides of the box.
fn barrier(bounds: &BoxProblem, x: &[f64]) -> f64 {
    let mut b = 0.0;
    for i in 0..x.len() {
        if bounds.has_lower(i) {
            b -= bounds.slack_lower(x, i).ln();
        }
        if bounds.has_upper(i) {
            b -= bounds.slack_upper(x, i).ln();
        }
    }
    b
}

/// Number of finite bound sides.
fn side_count(bounds: &BoxProblem) -> usize {
    (0..bounds.lower.len())
        .map(|i| usize::from(bounds.has_lower(i)) + usize::from(bounds.has_upper(i)))
        .sum()
}

/// Start point clamped strictly inside the box.
fn interior_start(options: &InteriorPointOptions) -> Vec<f64> {
    let m = options.start_margin;
    options
        .x0
        .iter()
        .zip(options.lower.iter().zip(&options.upper))
        .map(|(&x, (&l, &u))| {
            let (lo, hi) = match (l.is_finite(), u.is_finite()) {
                (true, true) => (l + m * (u - l), u - m * (u - l)),
                (true, false) => (l + m * l.abs().max(1.0), f64::INFINITY),
                (false, true) => (f64::NEG_INFINITY, u - m * u.abs().max(1.0)),
                (false, false) => (f64::NEG_INFINITY, f64::INFINITY),
            };
            x.clamp(lo, hi)
        })
        .collect()
}

/// Fills `g` with a finite-difference gradient at `x` (value `fx`), every probe strictly
/// inside the box.
fn fd_gradient<F: FnMut(&[f64]) -> f64>(
    ev: &mut Evaluator<F>,
    bounds: &BoxProblem,
    kind: FiniteDifference,
    step: f64,
    x: &[f64],
    fx: f64,
    g: &mut [f64],
) -> Result<(), Exhausted> {
    let mut probe = x.to_vec();
    // One-sided difference quotient in direction `dir`, or None if the probe is not finite.
    let mut one_sided =
        |ev: &mut Evaluator<F>, i: usize, h: f64| -> Result<Option<f64>, Exhausted> {
            probe[i] = x[i] + h;
            let actual = probe[i] - x[i];
            let v = ev.eval(&probe)?;
            probe[i] = x[i];
            Ok((v.is_finite() && actual != 0.0).then(|| (v - fx) / actual))
        };
    for i in 0..x.len() {
        let h = step * x[i].abs().max(1.0);
        let room_up = bounds.slack_upper(x, i);
        let room_down = bounds.slack_lower(x, i);
        g[i] = match kind {
            FiniteDifference::Forward => {
                // Forward if there is room, else backward, else half the larger room.
                let (first, second) = if room_up >= 2.0 * h {
                    (h, -h.min(0.5 * room_down))
                } else if room_down >= 2.0 * h {
                    (-h, h.min(0.5 * room_up))
                } else if room_up >= room_down {
                    (0.5 * room_up, -0.5 * room_down)
                } else {
                    (-0.5 * room_down, 0.5 * room_up)
                };
                match one_sided(ev, i, first)? {
                    Some(d) => d,
                    None => one_sided(ev, i, second)?.unwrap_or(0.0),
                }
            }
            FiniteDifference::Central => {
                let hc = h.min(0.5 * room_up).min(0.5 * room_down);
                let plus = one_sided(ev, i, hc)?;
                let minus = one_sided(ev, i, -hc)?;
                match (plus, minus) {
                    // The mean of the two one-sided quotients is the central difference.
                    (Some(p), Some(m)) => 0.5 * (p + m),
                    (Some(d), None) | (None, Some(d)) => d,
                    (None, None) => 0.0,
                }
            }
        };
    }
    Ok(())
}

/// Ipopt's scaled KKT error of the barrier problem with parameter `mu`.
fn kkt_error(bounds: &BoxProblem, x: &[f64], g: &[f64], zl: &[f64], zu: &[f64], mu: f64) -> f64 {
    let n = x.len();
    let m = side_count(bounds);
    let z_sum: f64 = zl.iter().chain(zu).sum();
    let s_d = if m == 0 {
        1.0
    } else {
        (z_sum / m as f64).max(DUAL_SCALE_MAX) / DUAL_SCALE_MAX
    };
    let mut stationarity = 0.0_f64;
    let mut complementarity = 0.0_f64;
    for i in 0..n {
        stationarity = stationarity.max((g[i] - zl[i] + zu[i]).abs());
        if bounds.has_lower(i) {
            complementarity = complementarity.max((bounds.slack_lower(x, i) * zl[i] - mu).abs());
        }
        if bounds.has_upper(i) {
            complementarity = complementarity.max((bounds.slack_upper(x, i) * zu[i] - mu).abs());
        }
    }
    (stationarity / s_d).max(complementarity / s_d)
}

/// Largest `alpha` in (0, 1] with `v + alpha dv >= (1 - tau) v` for every positive `v`.
fn fraction_to_boundary(v: &[f64], dv: &[f64], tau: f64) -> f64 {
    v.iter()
        .zip(dv)
        .filter(|&(_, &d)| d < 0.0)
        .map(|(&v, &d)| -tau * v / d)
        .fold(1.0, f64::min)
}

/// Damped BFGS update of the row-major `n x n` matrix `b`. Returns false if skipped.
fn bfgs_update(b: &mut [f64], s: &[f64], y: &[f64], first: bool) -> bool {
    let n = s.len();
    let sy: f64 = s.iter().zip(y).map(|(a, b)| a * b).sum();
    let yy: f64 = y.iter().map(|v| v * v).sum();
    if first && sy > 0.0 && yy > 0.0 {
        // Shanno-Phua scaling of the initial identity.
        let scale = yy / sy;
        b.iter_mut().for_each(|v| *v = 0.0);
        for i in 0..n {
            b[i * n + i] = scale;
        }
    }
    let bs: Vec<f64> = (0..n)
        .map(|i| (0..n).map(|j| b[i * n + j] * s[j]).sum())
        .collect();
    let sbs: f64 = s.iter().zip(&bs).map(|(a, b)| a * b).sum();
    if !(sbs > 0.0 && sbs.is_finite()) {
        return false;
    }
    // Powell damping: r = theta y + (1 - theta) B s keeps s'r >= 0.2 s'Bs.
    let theta = if sy >= 0.2 * sbs {
        1.0
    } else {
        0.8 * sbs / (sbs - sy)
    };
    let r: Vec<f64> = y
        .iter()
        .zip(&bs)
        .map(|(y, bs)| theta * y + (1.0 - theta) * bs)
        .collect();
    let sr: f64 = s.iter().zip(&r).map(|(a, b)| a * b).sum();
    if !(sr > 0.0 && sr.is_finite()) {
        return false;
    }
    for i in 0..n {
        for j in 0..n {
            b[i * n + j] += r[i] * r[j] / sr - bs[i] * bs[j] / sbs;
        }
    }
    // Keep it exactly symmetric.
    for i in 0..n {
        for j in 0..i {
            let v = 0.5 * (b[i * n + j] + b[j * n + i]);
            b[i * n + j] = v;
            b[j * n + i] = v;
        }
    }
    b.iter().all(|v| v.is_finite())
}

fn identity(n: usize) -> Vec<f64> {
    let mut b = vec![0.0; n * n];
    for i in 0..n {
        b[i * n + i] = 1.0;
    }
    b
}

/// Solves `(B + diag(sigma)) dx = rhs`; None if the matrix is not positive definite.
fn newton_step(b: &[f64], sigma: &[f64], rhs: &[f64]) -> Option<Vec<f64>> {
    let n = rhs.len();
    let m = Mat::<f64>::from_fn(n, n, |i, j| {
        b[i * n + j] + if i == j { sigma[i] } else { 0.0 }
    });
    let llt = m.llt(Side::Lower).ok()?;
    let r = Mat::<f64>::from_fn(n, 1, |i, _| rhs[i]);
    let dx = llt.solve(&r);
    let dx: Vec<f64> = (0..n).map(|i| dx[(i, 0)]).collect();
    dx.iter().all(|v| v.is_finite()).then_some(dx)
}

/// Primal-dual state of the barrier problem.
struct State {
    x: Vec<f64>,
    f: f64,
    g: Vec<f64>,
    zl: Vec<f64>,
    zu: Vec<f64>,
}

fn run<F, G>(f: F, mut gradient: Gradient<G>, options: &InteriorPointOptions) -> InteriorPointResult
where
    F: FnMut(&[f64]) -> f64,
    G: FnMut(&[f64], &mut [f64]) -> bool,
{
    let n = options.x0.len();
    let bounds = options.problem();
    let x0 = interior_start(options);
    let mut ev = Evaluator {
        f,
        evaluations: 0,
        gradient_evaluations: 0,
        max_evaluations: options.max_evaluations,
        best_x: x0.clone(),
        best_f: f64::INFINITY,
    };
    let mu_min = options.tol / 10.0;
    let mut mu = options.mu0.max(mu_min);
    let mut iterations = 0;
    let mut barrier_updates = 0;

    // Gradient at x (value fx) into g; Ok(false) if not available.
    let mut grad_at = |ev: &mut Evaluator<F>, x: &[f64], fx: f64, g: &mut [f64]| match &mut gradient
    {
        Gradient::FiniteDifference { kind, step } => {
            fd_gradient(ev, &bounds, *kind, *step, x, fx, g).map(|()| true)
        }
        Gradient::Analytic(grad) => {
            ev.gradient_evaluations += 1;
            Ok(grad(x, g) && g.iter().all(|v| v.is_finite()))
        }
    };

    let finish = |ev: Evaluator<F>, st: &State, iterations, barrier_updates, mu, stop_reason| {
        let optimality = kkt_error(&bounds, &st.x, &st.g, &st.zl, &st.zu, 0.0);
        InteriorPointResult {
            best: BestPoint {
                x: ev.best_x,
                f: ev.best_f,
            },
            x: st.x.clone(),
            f: st.f,
            evaluations: ev.evaluations,
            gradient_evaluations: ev.gradient_evaluations,
            iterations,
            barrier_updates,
            mu,
            optimality,
            stop_reason,
        }
    };

    let centred_duals = |x: &[f64], mu: f64| -> (Vec<f64>, Vec<f64>) {
        // mu / s on the finite lower (or upper) sides, 0 on the infinite ones.
        let side = |upper: bool| -> Vec<f64> {
            (0..n)
                .map(|i| {
                    let (finite, slack) = if upper {
                        (bounds.has_upper(i), bounds.slack_upper(x, i))
                    } else {
                        (bounds.has_lower(i), bounds.slack_lower(x, i))
                    };
                    if finite { mu / slack } else { 0.0 }
                })
                .collect()
        };
        (side(false), side(true))
    };
    let (zl, zu) = centred_duals(&x0, mu);
    let mut st = State {
        f: f64::INFINITY,
        g: vec![0.0; n],
        x: x0,
        zl,
        zu,
    };
    // The budget is at least 1, so the start point is always evaluated.
    st.f = ev.eval(&st.x).unwrap_or(f64::INFINITY);
    if !st.f.is_finite() {
        return finish(ev, &st, 0, 0, mu, StopReason::InfeasibleStart);
    }
    let mut g = vec![0.0; n];
    match grad_at(&mut ev, &st.x, st.f, &mut g) {
        Ok(true) => st.g = g.clone(),
        Ok(false) => return finish(ev, &st, 0, 0, mu, StopReason::InfeasibleStart),
        Err(Exhausted) => return finish(ev, &st, 0, 0, mu, StopReason::MaxEvaluations),
    }

    let tol = options.tol * st.g.iter().fold(1.0_f64, |m, v| m.max(v.abs()));
    let mut b = identity(n);
    let mut fresh = true;
    let mut first_update = true;
    let mut force_decrease = false;
    let mut trial = vec![0.0; n];
    let stop = loop {
        if kkt_error(&bounds, &st.x, &st.g, &st.zl, &st.zu, 0.0) <= tol {
            break StopReason::Converged;
        }
        // Monotone barrier update, possibly several decreases at once.
        while mu > mu_min
            && (force_decrease
                || kkt_error(&bounds, &st.x, &st.g, &st.zl, &st.zu, mu) <= BARRIER_TOL_FACTOR * mu)
        {
            mu = mu_min.max((options.mu_factor * mu).min(mu.powf(MU_EXPONENT)));
            barrier_updates += 1;
            force_decrease = false;
        }
        force_decrease = false;
        if iterations >= options.max_iterations {
            break StopReason::MaxIterations;
        }

        // Primal-dual Newton direction of the barrier problem.
        let mut sigma = vec![0.0; n];
        let mut grad_phi = st.g.clone();
        for i in 0..n {
            if bounds.has_lower(i) {
                let s = bounds.slack_lower(&st.x, i);
                sigma[i] += st.zl[i] / s;
                grad_phi[i] -= mu / s;
            }
            if bounds.has_upper(i) {
                let s = bounds.slack_upper(&st.x, i);
                sigma[i] += st.zu[i] / s;
                grad_phi[i] += mu / s;
            }
        }
        let rhs: Vec<f64> = grad_phi.iter().map(|v| -v).collect();
        let dx = newton_step(&b, &sigma, &rhs);
        let slope = dx.as_ref().map_or(f64::NAN, |dx| {
            grad_phi.iter().zip(dx).map(|(g, d)| g * d).sum()
        });
        let (dx, slope) = match dx {
            Some(dx) if slope < 0.0 => (dx, slope),
            _ if !fresh => {
                b = identity(n);
                fresh = true;
                first_update = true;
                continue;
            }
            // The steepest barrier descent direction has no descent either: gradient zero to
            // working precision.
            _ => break StopReason::LineSearchFailed,
        };

        // Fraction to the boundary for the primal and dual steps.
        let tau = options.fraction_to_boundary.max(1.0 - mu);
        let mut s_all = Vec::with_capacity(2 * n);
        let mut ds_all = Vec::with_capacity(2 * n);
        let mut z_all = Vec::with_capacity(2 * n);
        let mut dz_all = Vec::with_capacity(2 * n);
        let mut dzl = vec![0.0; n];
        let mut dzu = vec![0.0; n];
        for i in 0..n {
            if bounds.has_lower(i) {
                let s = bounds.slack_lower(&st.x, i);
                dzl[i] = mu / s - st.zl[i] - st.zl[i] / s * dx[i];
                s_all.push(s);
                ds_all.push(dx[i]);
                z_all.push(st.zl[i]);
                dz_all.push(dzl[i]);
            }
            if bounds.has_upper(i) {
                let s = bounds.slack_upper(&st.x, i);
                dzu[i] = mu / s - st.zu[i] + st.zu[i] / s * dx[i];
                s_all.push(s);
                ds_all.push(-dx[i]);
                z_all.push(st.zu[i]);
                dz_all.push(dzu[i]);
            }
        }
        let alpha_max = fraction_to_boundary(&s_all, &ds_all, tau);
        let alpha_z = fraction_to_boundary(&z_all, &dz_all, tau);

        // Backtracking Armijo line search on phi_mu.
        let phi0 = st.f + mu * barrier(&bounds, &st.x);
        let mut alpha = alpha_max;
        let mut accepted = None;
        let mut exhausted = false;
        for _ in 0..options.max_backtracks {
            for i in 0..n {
                trial[i] = st.x[i] + alpha * dx[i];
            }
            // Rounding can put a trial on the bound when a slack is tiny: shrink, no evaluation.
            if bounds.strictly_inside(&trial) {
                match ev.eval(&trial) {
                    Err(Exhausted) => {
                        exhausted = true;
                        break;
                    }
                    Ok(ft) if ft.is_finite() => {
                        let phi = ft + mu * barrier(&bounds, &trial);
                        if phi <= phi0 + ARMIJO * alpha * slope {
                            accepted = Some(ft);
                            break;
                        }
                    }
                    Ok(_) => {}
                }
            }
            alpha *= 0.5;
        }
        if exhausted {
            break StopReason::MaxEvaluations;
        }
        // A step fails without an acceptable trial, or where the analytic gradient is
        // unavailable at it.
        let stepped = match accepted {
            None => None,
            Some(f_new) => match grad_at(&mut ev, &trial, f_new, &mut g) {
                Ok(true) => Some(f_new),
                Ok(false) => None,
                Err(Exhausted) => {
                    // Keep the accepted point as the final iterate; its gradient is the old one.
                    st.x.copy_from_slice(&trial);
                    st.f = f_new;
                    break StopReason::MaxEvaluations;
                }
            },
        };
        let Some(f_new) = stepped else {
            if fresh {
                break StopReason::LineSearchFailed;
            }
            b = identity(n);
            fresh = true;
            first_update = true;
            continue;
        };

        let step: Vec<f64> = dx.iter().map(|d| alpha * d).collect();
        let y: Vec<f64> = g.iter().zip(&st.g).map(|(a, b)| a - b).collect();
        let relative_step = step
            .iter()
            .zip(&st.x)
            .map(|(s, x)| s.abs() / x.abs().max(1.0))
            .fold(0.0, f64::max);
        st.x.copy_from_slice(&trial);
        st.f = f_new;
        st.g.copy_from_slice(&g);
        // Dual step, then the safeguard that keeps z within a factor of mu / s.
        for i in 0..n {
            if bounds.has_lower(i) {
                let s = bounds.slack_lower(&st.x, i);
                let z = st.zl[i] + alpha_z * dzl[i];
                st.zl[i] = z.clamp(mu / (DUAL_SAFEGUARD * s), DUAL_SAFEGUARD * mu / s);
            }
            if bounds.has_upper(i) {
                let s = bounds.slack_upper(&st.x, i);
                let z = st.zu[i] + alpha_z * dzu[i];
                st.zu[i] = z.clamp(mu / (DUAL_SAFEGUARD * s), DUAL_SAFEGUARD * mu / s);
            }
        }
        if bfgs_update(&mut b, &step, &y, first_update) {
            first_update = false;
            fresh = false;
        }
        iterations += 1;
        if relative_step < options.step_tol {
            if mu > mu_min {
                force_decrease = true;
            } else {
                break StopReason::StepTolerance;
            }
        }
    };
    finish(ev, &st, iterations, barrier_updates, mu, stop)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rosenbrock(x: &[f64]) -> f64 {
        x.windows(2)
            .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
            .sum()
    }

    fn boxed(x0: Vec<f64>, lo: f64, hi: f64) -> InteriorPointOptions {
        let n = x0.len();
        InteriorPointOptions::new(x0, vec![lo; n], vec![hi; n])
    }

    fn strictly_inside(x: &[f64], o: &InteriorPointOptions) -> bool {
        x.iter()
            .zip(o.lower.iter().zip(&o.upper))
            .all(|(v, (l, u))| l < v && v < u)
    }

    /// Runs `minimize` and records every evaluated point.
    fn recorded<F: Fn(&[f64]) -> f64>(
        f: F,
        o: &InteriorPointOptions,
    ) -> (InteriorPointResult, Vec<Vec<f64>>) {
        let mut points = Vec::new();
        let r = minimize(
            |x: &[f64]| {
                points.push(x.to_vec());
                f(x)
            },
            o,
        )
        .expect("valid options");
        (r, points)
    }

    #[test]
    fn converges_on_rosenbrock_with_interior_optimum() {
        for kind in [FiniteDifference::Forward, FiniteDifference::Central] {
            // |grad f(x0)| is about 500: tol 1e-9 asks for a KKT error below 5e-7, more than
            // forward differences resolve, so the run may also end with a failed line search.
            let o = InteriorPointOptions {
                finite_difference: kind,
                tol: 1e-9,
                ..boxed(vec![-1.2, 1.0, -0.5, 0.3], -2.0, 2.0)
            };
            let (r, points) = recorded(rosenbrock, &o);
            assert!(
                matches!(
                    r.stop_reason,
                    StopReason::Converged | StopReason::LineSearchFailed
                ),
                "{kind:?}: {r:?}"
            );
            for v in &r.best.x {
                assert!((v - 1.0).abs() < 1e-4, "{kind:?}: {r:?}");
            }
            assert!(r.best.f < 1e-8, "{kind:?}: {r:?}");
            assert_eq!(r.evaluations, points.len());
            assert!(points.iter().all(|p| strictly_inside(p, &o)));
            assert!(r.barrier_updates > 0 && r.mu < 1e-6, "{r:?}");
        }
    }

    #[test]
    fn converges_on_a_coupled_quadratic_in_12_dimensions() {
        // The planner's shape: 4 waypoints x (x, y, altitude) in a box.
        let n = 12;
        let centre: Vec<f64> = (0..n)
            .map(|i| [3.0, -4.0, 12.0][i % 3] + i as f64 * 0.1)
            .collect();
        let f = |x: &[f64]| {
            let d: Vec<f64> = x.iter().zip(&centre).map(|(a, c)| a - c).collect();
            let mut v = 0.0;
            for i in 0..n {
                v += (1.0 + i as f64) * d[i] * d[i];
                if i + 1 < n {
                    v += 0.5 * d[i] * d[i + 1];
                }
            }
            v
        };
        let lower: Vec<f64> = (0..n).map(|i| [-15.0, -15.0, 1.0][i % 3]).collect();
        let upper: Vec<f64> = (0..n).map(|i| [15.0, 15.0, 26.0][i % 3]).collect();
        let x0: Vec<f64> = (0..n).map(|i| [0.0, 0.0, 8.0][i % 3]).collect();
        let o = InteriorPointOptions::new(x0, lower, upper);
        let (r, points) = recorded(f, &o);
        assert_eq!(r.stop_reason, StopReason::Converged, "{r:?}");
        for (v, c) in r.best.x.iter().zip(&centre) {
            assert!((v - c).abs() < 1e-4, "{r:?}");
        }
        assert!(points.iter().all(|p| strictly_inside(p, &o)));
    }

    #[test]
    fn approaches_a_bound_located_optimum_from_inside() {
        // Unconstrained minimum at (3, -2, 0.5): two coordinates beyond the box [-1, 1].
        let c = [3.0, -2.0, 0.5];
        let f = |x: &[f64]| {
            x.iter().zip(&c).map(|(a, c)| (a - c).powi(2)).sum::<f64>() + 0.3 * x[0] * x[2]
        };
        let o = boxed(vec![0.0; 3], -1.0, 1.0);
        let (r, points) = recorded(f, &o);
        // Optimum: x0 = 1, x1 = -1, x2 = 0.5 - 0.15 = 0.35.
        let expected = [1.0, -1.0, 0.35];
        for (v, e) in r.best.x.iter().zip(&expected) {
            assert!((v - e).abs() < 1e-5, "{r:?}");
        }
        assert!(strictly_inside(&r.best.x, &o));
        assert!(points.iter().all(|p| strictly_inside(p, &o)));
        assert!(
            matches!(
                r.stop_reason,
                StopReason::Converged | StopReason::StepTolerance
            ),
            "{r:?}"
        );
    }

    #[test]
    fn improves_on_the_start_of_a_nonconvex_objective() {
        let f = |x: &[f64]| {
            x.iter()
                .enumerate()
                .map(|(i, v)| (v * (1.0 + 0.2 * i as f64)).sin() + 0.05 * v * v)
                .sum::<f64>()
        };
        let x0 = vec![0.5; 12];
        let o = InteriorPointOptions {
            max_evaluations: 400,
            ..boxed(x0.clone(), -6.0, 6.0)
        };
        let (r, points) = recorded(f, &o);
        assert!(r.best.f < f(&x0) - 1.0, "{r:?}");
        assert!(r.evaluations <= 400 && r.evaluations == points.len());
        assert!(points.iter().all(|p| strictly_inside(p, &o)));
    }

    #[test]
    fn survives_infinite_regions() {
        // +inf beyond the cut x0 + x1 > 1 (and NaN below x0 < -1.5); the smooth part's minimum
        // (2, 2) is in the infeasible region, so the search presses against the cut.
        let f = |x: &[f64]| {
            if x[0] + x[1] > 1.0 {
                f64::INFINITY
            } else if x[0] < -1.5 {
                f64::NAN
            } else {
                (x[0] - 2.0).powi(2) + (x[1] - 2.0).powi(2)
            }
        };
        for kind in [FiniteDifference::Forward, FiniteDifference::Central] {
            let o = InteriorPointOptions {
                finite_difference: kind,
                max_evaluations: 500,
                ..boxed(vec![-1.0, -1.0], -3.0, 3.0)
            };
            let (r, points) = recorded(f, &o);
            assert!(
                r.best.f.is_finite() && r.best.f < 4.5 + 1e-2,
                "{kind:?}: {r:?}"
            );
            assert!(r.best.x[0] + r.best.x[1] <= 1.0);
            assert!(r.f.is_finite() && r.evaluations <= 500);
            assert!(points.iter().all(|p| strictly_inside(p, &o)));
        }
        // A start in the infinite region stops at once.
        let r = minimize(f, &boxed(vec![1.0, 1.0], -3.0, 3.0)).expect("valid");
        assert_eq!(r.stop_reason, StopReason::InfeasibleStart);
        assert_eq!((r.evaluations, r.best.f), (1, f64::INFINITY));
    }

    #[test]
    fn start_is_clamped_strictly_inside_and_budget_is_hard() {
        let o = InteriorPointOptions {
            max_evaluations: 7,
            ..boxed(vec![5.0, -5.0, 0.0], -1.0, 1.0)
        };
        let (r, points) = recorded(rosenbrock, &o);
        assert_eq!(points[0], vec![0.98, -0.98, 0.0]);
        assert_eq!(r.stop_reason, StopReason::MaxEvaluations);
        assert_eq!((r.evaluations, points.len()), (7, 7));
        // One-sided bounds.
        let o = InteriorPointOptions::new(
            vec![-5.0, 5.0],
            vec![2.0, f64::NEG_INFINITY],
            vec![f64::INFINITY, -4.0],
        );
        let (r, points) = recorded(|x: &[f64]| (x[0] - 3.0).powi(2) + x[1] * x[1], &o);
        assert_eq!(points[0], vec![2.02, -4.04]);
        assert!(points.iter().all(|p| strictly_inside(p, &o)));
        assert!((r.best.x[0] - 3.0).abs() < 1e-4 && (r.best.x[1] + 4.0).abs() < 1e-4);
    }

    #[test]
    fn analytic_gradient_matches_finite_differences() {
        let grad = |x: &[f64], g: &mut [f64]| {
            g.iter_mut().for_each(|v| *v = 0.0);
            for i in 0..x.len() - 1 {
                let t = x[i + 1] - x[i] * x[i];
                g[i] += -400.0 * x[i] * t - 2.0 * (1.0 - x[i]);
                g[i + 1] += 200.0 * t;
            }
            true
        };
        let o = InteriorPointOptions {
            tol: 1e-10,
            ..boxed(vec![-1.2, 1.0, 0.0], -2.0, 2.0)
        };
        let r = minimize_with_gradient(rosenbrock, grad, &o).expect("valid");
        assert_eq!(r.stop_reason, StopReason::Converged, "{r:?}");
        assert!(r.gradient_evaluations > 0);
        assert!(r.best.x.iter().all(|v| (v - 1.0).abs() < 1e-5), "{r:?}");
        let fd = minimize(rosenbrock, &o).expect("valid");
        assert!(fd.best.x.iter().all(|v| (v - 1.0).abs() < 1e-4), "{fd:?}");
        assert!(fd.evaluations > r.evaluations);
    }

    #[test]
    fn deterministic() {
        let o = boxed(vec![-1.2, 1.0, -0.5, 0.3], -2.0, 2.0);
        let a = minimize(rosenbrock, &o).expect("valid");
        let b = minimize(rosenbrock, &o).expect("valid");
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
        assert!(
            a.best
                .x
                .iter()
                .zip(&b.best.x)
                .all(|(p, q)| p.to_bits() == q.to_bits())
        );
    }

    #[test]
    fn bad_options_are_rejected() {
        let good = || boxed(vec![0.0; 3], -1.0, 1.0);
        let err = |o: InteriorPointOptions| minimize(rosenbrock, &o).err();
        assert!(good().validate().is_ok());
        assert_eq!(
            err(InteriorPointOptions::new(vec![], vec![], vec![])),
            Some(OptimError::EmptyDimension)
        );
        assert_eq!(
            err(InteriorPointOptions {
                upper: vec![1.0; 2],
                ..good()
            }),
            Some(OptimError::LengthMismatch {
                what: "upper",
                expected: 3,
                got: 2
            })
        );
        assert!(matches!(
            err(InteriorPointOptions {
                x0: vec![0.0, f64::INFINITY, 0.0],
                ..good()
            }),
            Some(OptimError::NonFiniteX0 { index: 1, .. })
        ));
        for (l, u) in [
            (1.0, 1.0),
            (2.0, 1.0),
            (f64::NAN, 1.0),
            (f64::INFINITY, f64::INFINITY),
        ] {
            assert!(matches!(
                err(InteriorPointOptions {
                    lower: vec![-1.0, -1.0, l],
                    upper: vec![1.0, 1.0, u],
                    ..good()
                }),
                Some(OptimError::InvalidBounds { index: 2, .. })
            ));
        }
        let cases: Vec<(InteriorPointOptions, &str)> = vec![
            (
                InteriorPointOptions {
                    max_evaluations: 0,
                    ..good()
                },
                "max_evaluations",
            ),
            (
                InteriorPointOptions {
                    max_iterations: 0,
                    ..good()
                },
                "max_iterations",
            ),
            (
                InteriorPointOptions {
                    fd_step: Some(0.0),
                    ..good()
                },
                "fd_step",
            ),
            (
                InteriorPointOptions {
                    mu0: f64::NAN,
                    ..good()
                },
                "mu0",
            ),
            (
                InteriorPointOptions {
                    mu_factor: 1.0,
                    ..good()
                },
                "mu_factor",
            ),
            (
                InteriorPointOptions {
                    tol: -1.0,
                    ..good()
                },
                "tol",
            ),
            (
                InteriorPointOptions {
                    step_tol: f64::INFINITY,
                    ..good()
                },
                "step_tol",
            ),
            (
                InteriorPointOptions {
                    fraction_to_boundary: 1.0,
                    ..good()
                },
                "fraction_to_boundary",
            ),
            (
                InteriorPointOptions {
                    start_margin: 0.5,
                    ..good()
                },
                "start_margin",
            ),
            (
                InteriorPointOptions {
                    max_backtracks: 0,
                    ..good()
                },
                "max_backtracks",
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
        let e = err(InteriorPointOptions {
            mu_factor: 1.5,
            ..good()
        })
        .expect("invalid");
        assert_eq!(
            e.to_string(),
            "mu_factor = 1.5 is invalid: must be in (0, 1)"
        );
    }
}
