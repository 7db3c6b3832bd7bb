//! GP hyperparameter training: maximise the log marginal likelihood (LML) of a set of training
//! maps, as the paper trained theta = {sn^2, sf^2, l} "on multiple maps at the required
//! resolution" (Section IV-A; Rasmussen & Williams 2006, Section 5.4).
//!
//! Model for each map i (values y_i at the grid's cell centres X):
//! y_i = c 1 + f_i + eps_i, f_i ~ GP(0, k), eps_i ~ N(0, sn^2 I), maps independent with shared
//! theta and constant mean c. With A = K(X, X) + sn^2 I,
//!
//! LML(theta, c) = sum_i [-1/2 r_i^T A^-1 r_i] - m/2 log|A| - m n/2 log(2 pi),  r_i = y_i - c 1.
//!
//! The mean is profiled out in closed form (generalised least squares given theta), so the
//! optimiser searches only the three log hyperparameters. Every map shares A, so one LML and
//! gradient evaluation costs one Cholesky factorisation and one inverse whatever the number of maps.

use crate::grid::Grid;
use crate::kernel::Kernel;
use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Accum, Mat, Par, Side};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::fmt::Write as _;
use terrain_config::{GpConfig, KernelKind};
use terrain_optim::OptimError;
use terrain_optim::box_bfgs::{self, Outcome, Stop};

/// Length scale, signal variance and noise variance in natural units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpHyperparameters {
    pub length_scale_m: f64,
    pub signal_variance: f64,
    pub noise_variance: f64,
}

/// Optimiser settings for [`fit_gp`].
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    /// An extra start tried before the built-in ones (clamped into the search bounds).
    pub initial: Option<GpHyperparameters>,
    /// BFGS iteration cap per start.
    pub max_iterations: usize,
    /// Converged when every component of the projected LML gradient with respect to the log
    /// hyperparameters is at most this times the number of data values. The LML and its curvature
    /// grow with the data, so a per-value tolerance means the same parameter accuracy at any size.
    pub gradient_tolerance: f64,
    /// Converged when an accepted step changes the LML by at most this fraction of its magnitude.
    pub relative_tolerance: f64,
    /// Run the starts on up to `std::thread::available_parallelism()` threads. The result is the
    /// same either way.
    pub parallel: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            initial: None,
            max_iterations: 200,
            gradient_tolerance: 1e-7,
            relative_tolerance: 1e-12,
            parallel: true,
        }
    }
}

/// Trained hyperparameters, the profiled constant mean and the optimiser's bookkeeping.
#[derive(Debug, Clone, PartialEq)]
pub struct GpFit {
    pub kernel: KernelKind,
    pub length_scale_m: f64,
    pub signal_variance: f64,
    pub noise_variance: f64,
    /// GLS estimate of the constant mean at the fitted hyperparameters.
    pub mean: f64,
    /// Total LML over all maps at the fit, mean profiled out.
    pub log_marginal_likelihood: f64,
    /// BFGS iterations summed over all starts.
    pub iterations: usize,
    /// LML + gradient evaluations summed over all starts (one Cholesky + one inverse each).
    pub evaluations: usize,
    /// Whether the winning start met a convergence test rather than the iteration cap or a
    /// line-search stall.
    pub converged: bool,
}

impl GpFit {
    pub fn to_kernel(&self) -> Kernel {
        Kernel::new(self.kernel, self.length_scale_m, self.signal_variance)
    }

    pub fn to_gp_config(&self) -> GpConfig {
        GpConfig {
            kernel: self.kernel,
            length_scale_m: self.length_scale_m,
            signal_variance: self.signal_variance,
            noise_variance: self.noise_variance,
            prior_mean: self.mean,
            training_resolution_m: None,
        }
    }

    /// The `[gp]` section of a terrain-ipp config. Floats are written with `{:?}`, the shortest
    /// representation that round-trips and always has a '.' or exponent, so TOML reads a float.
    pub fn to_toml(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# Trained by maximising the log marginal likelihood: LML = {:?} \
             ({} iterations, {} evaluations{}).",
            self.log_marginal_likelihood,
            self.iterations,
            self.evaluations,
            if self.converged {
                ""
            } else {
                ", NOT converged"
            }
        );
        let _ = writeln!(s, "[gp]");
        let _ = writeln!(s, "kernel = \"{}\"", self.kernel);
        let _ = writeln!(s, "length_scale_m = {:?}", self.length_scale_m);
        let _ = writeln!(s, "signal_variance = {:?}", self.signal_variance);
        let _ = writeln!(s, "noise_variance = {:?}", self.noise_variance);
        let _ = writeln!(s, "prior_mean = {:?}", self.mean);
        s
    }
}

/// The profiled LML at given hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmlEvaluation {
    pub value: f64,
    /// GLS mean that maximises the LML over c at these hyperparameters.
    pub mean: f64,
    /// d LML / d(log l, log sf^2, log sn^2). The mean is profiled, so by the envelope theorem
    /// this is also the gradient at fixed c = `mean`.
    pub gradient: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrainError {
    #[error("no training maps given")]
    NoMaps,
    #[error(
        "the grid needs at least one cell and a finite positive resolution \
         (got {rows} x {cols} at {resolution_m} m)"
    )]
    InvalidGrid {
        rows: usize,
        cols: usize,
        resolution_m: f64,
    },
    #[error("map {map} has {actual} values, expected {expected} (the grid's cell count)")]
    WrongLength {
        map: usize,
        expected: usize,
        actual: usize,
    },
    #[error("map {map} cell {cell} is not finite ({value})")]
    NonFinite { map: usize, cell: usize, value: f64 },
    #[error("the training maps are constant: there is no variance to fit")]
    ConstantMaps,
    #[error("{name} must be {requirement} (got {value})")]
    InvalidParameter {
        name: &'static str,
        value: f64,
        requirement: &'static str,
    },
    #[error("K + sigma_n^2 I is not positive definite (pivot {index}); check the hyperparameters")]
    NotPositiveDefinite { index: usize },
    #[error("the log marginal likelihood is not finite at these hyperparameters")]
    NonFiniteLikelihood,
    #[error("hyperparameter optimisation failed: {reason}")]
    OptimisationFailed { reason: String },
}

/// Profiled LML and its gradient for `maps` on `grid` under `kernel` and noise variance.
pub fn log_marginal_likelihood<M: AsRef<[f64]>>(
    grid: &Grid,
    maps: &[M],
    kernel: &Kernel,
    noise_variance: f64,
) -> Result<LmlEvaluation, TrainError> {
    let problem = Problem::new(grid, maps)?;
    positive("length_scale_m", kernel.length_scale_m)?;
    positive("signal_variance", kernel.signal_variance)?;
    positive("noise_variance", noise_variance)?;
    problem
        .evaluate(kernel, noise_variance, true)
        .map_err(EvalError::into_train_error)
}

/// Fits (l, sf^2, sn^2) and the constant mean to `maps` by maximising their summed LML.
///
/// Projected BFGS over the log hyperparameters from a few deterministic starts; the best optimum
/// wins. Bounds: l in [resolution / 10, 10 x the longer side of the map], both variances in
/// [1e-6, 1e3] x the pooled sample variance of the data.
pub fn fit_gp<M: AsRef<[f64]>>(
    grid: &Grid,
    maps: &[M],
    kind: KernelKind,
    options: &FitOptions,
) -> Result<GpFit, TrainError> {
    let problem = Problem::new(grid, maps)?;
    for (name, v) in [
        ("gradient_tolerance", options.gradient_tolerance),
        ("relative_tolerance", options.relative_tolerance),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(TrainError::InvalidParameter {
                name,
                value: v,
                requirement: "finite and >= 0",
            });
        }
    }
    if let Some(h) = &options.initial {
        positive("initial length_scale_m", h.length_scale_m)?;
        positive("initial signal_variance", h.signal_variance)?;
        positive("initial noise_variance", h.noise_variance)?;
    }
    let var = problem.variance();
    if !(var.is_finite() && var > 0.0) {
        return Err(TrainError::ConstantMaps);
    }

    let res = problem.res;
    let side = res * problem.rows.max(problem.cols) as f64;
    let lo = [(res / 10.0).ln(), (1e-6 * var).ln(), (1e-6 * var).ln()];
    let hi = [(10.0 * side).ln(), (1e3 * var).ln(), (1e3 * var).ln()];

    // The usual local optima differ in l (short l with much noise versus long l with little), so
    // the starts span l geometrically between one cell and the map's side, each giving 80 % of
    // the data variance to the signal.
    let mut starts = Vec::new();
    if let Some(h) = &options.initial {
        starts.push([
            h.length_scale_m.ln(),
            h.signal_variance.ln(),
            h.noise_variance.ln(),
        ]);
    }
    let ratio = (side / res).max(1.0);
    for q in [0.25, 0.5, 0.75] {
        starts.push([
            (res * ratio.powf(q)).ln(),
            (0.8 * var).ln(),
            (0.2 * var).ln(),
        ]);
    }

    let stop = Stop {
        max_iterations: options.max_iterations,
        gradient_tolerance: options.gradient_tolerance * (problem.n * problem.m) as f64,
        relative_tolerance: options.relative_tolerance,
    };
    // Minimise -LML; the closure adapts the evaluation to the optimiser's log parameters.
    let objective = |x: &[f64; 3]| -> Option<(f64, [f64; 3])> {
        let kernel = Kernel::new(kind, x[0].exp(), x[1].exp());
        let e = problem.evaluate(&kernel, x[2].exp(), true).ok()?;
        Some((-e.value, e.gradient.map(|g| -g)))
    };

    // Starts are independent and deterministic, so running them concurrently changes nothing but
    // the wall time; batches of `threads` bound the memory (about four n x n matrices each).
    let threads = if options.parallel {
        std::thread::available_parallelism().map_or(1, |t| t.get())
    } else {
        1
    };
    let mut outcomes = Vec::with_capacity(starts.len());
    for batch in starts.chunks(threads.max(1)) {
        if batch.len() == 1 {
            outcomes.push(box_bfgs::minimise(objective, batch[0], lo, hi, &stop));
            continue;
        }
        std::thread::scope(|scope| {
            let stop = &stop;
            let handles: Vec<_> = batch
                .iter()
                .map(|&x0| {
                    let job = move || box_bfgs::minimise(objective, x0, lo, hi, stop);
                    std::thread::Builder::new()
                        .spawn_scoped(scope, job)
                        .map_err(|_| x0)
                })
                .collect();
            for h in handles {
                outcomes.push(match h {
                    Ok(h) => h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)),
                    // No thread to be had: run that start here instead.
                    Err(x0) => box_bfgs::minimise(objective, x0, lo, hi, stop),
                });
            }
        });
    }
    let mut best: Option<Outcome<3>> = None;
    let (mut iterations, mut evaluations) = (0, 0);
    for out in outcomes {
        let Some(out) = out.map_err(|e: OptimError| TrainError::OptimisationFailed {
            reason: e.to_string(),
        })?
        else {
            evaluations += 1;
            continue;
        };
        iterations += out.iterations;
        evaluations += out.evaluations;
        // Strictly better only, so ties go to the earlier start whatever the threading.
        if best.as_ref().is_none_or(|b| out.f < b.f) {
            best = Some(out);
        }
    }
    let Some(best) = best else {
        return Err(TrainError::OptimisationFailed {
            reason: "K + sigma_n^2 I was not positive definite at any start".into(),
        });
    };
    let [l, sf2, sn2] = best.x.map(f64::exp);
    // One more evaluation for the mean; the optimiser only tracked LML and gradient.
    let e = problem
        .evaluate(&Kernel::new(kind, l, sf2), sn2, false)
        .map_err(|e| TrainError::OptimisationFailed {
            reason: format!(
                "the optimum could not be re-evaluated: {}",
                e.into_train_error()
            ),
        })?;
    Ok(GpFit {
        kernel: kind,
        length_scale_m: l,
        signal_variance: sf2,
        noise_variance: sn2,
        mean: e.mean,
        log_marginal_likelihood: e.value,
        iterations,
        evaluations: evaluations + 1,
        converged: best.converged,
    })
}

/// Draws `count` maps y = mean + L z, L L^T = K + sn^2 I, z standard normal from a ChaCha8 stream
/// seeded with `seed` (map after map, cell by cell), so a seed always gives the same maps.
pub fn sample_gp_maps(
    grid: &Grid,
    kernel: &Kernel,
    noise_variance: f64,
    mean: f64,
    count: usize,
    seed: u64,
) -> Result<Vec<Vec<f64>>, TrainError> {
    check_grid(grid)?;
    positive("length_scale_m", kernel.length_scale_m)?;
    for (name, v) in [
        ("signal_variance", kernel.signal_variance),
        ("noise_variance", noise_variance),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(TrainError::InvalidParameter {
                name,
                value: v,
                requirement: "finite and >= 0",
            });
        }
    }
    if !mean.is_finite() {
        return Err(TrainError::InvalidParameter {
            name: "mean",
            value: mean,
            requirement: "finite",
        });
    }
    if count == 0 {
        return Ok(Vec::new());
    }
    let (a, _) = covariance(
        grid.rows,
        grid.cols,
        grid.resolution_m,
        kernel,
        noise_variance,
    );
    let llt = a.llt(Side::Lower).map_err(
        |faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }| {
            TrainError::NotPositiveDefinite { index }
        },
    )?;
    let n = grid.cells();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut z = Mat::<f64>::zeros(n, count);
    for j in 0..count {
        for v in z.col_as_slice_mut(j) {
            *v = StandardNormal.sample(&mut rng);
        }
    }
    let mut y = Mat::<f64>::zeros(n, count);
    faer::linalg::matmul::matmul(
        y.as_mut(),
        Accum::Replace,
        llt.L(),
        z.as_ref(),
        1.0,
        Par::Seq,
    );
    Ok((0..count)
        .map(|j| y.col_as_slice(j).iter().map(|v| mean + v).collect())
        .collect())
}

fn positive(name: &'static str, value: f64) -> Result<(), TrainError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(TrainError::InvalidParameter {
            name,
            value,
            requirement: "finite and > 0",
        })
    }
}

fn check_grid(grid: &Grid) -> Result<(), TrainError> {
    if grid.rows == 0
        || grid.cols == 0
        || !(grid.resolution_m.is_finite() && grid.resolution_m > 0.0)
    {
        return Err(TrainError::InvalidGrid {
            rows: grid.rows,
            cols: grid.cols,
            resolution_m: grid.resolution_m,
        });
    }
    Ok(())
}

/// On a regular grid the distance between cells depends only on (|d row|, |d col|), so the kernel
/// is evaluated once per offset (rows x cols values) instead of once per pair (n^2). Returns the
/// lower triangle of A = K + sn^2 I (the upper is left zero; only the lower is read) and the
/// kernel values per offset, indexed `d_row * cols + d_col`.
fn covariance(
    rows: usize,
    cols: usize,
    res: f64,
    kernel: &Kernel,
    noise_variance: f64,
) -> (Mat<f64>, Vec<f64>) {
    let table = offset_table(rows, cols, res, |d| kernel.eval(d));
    let n = rows * cols;
    let mut a = Mat::<f64>::zeros(n, n);
    for q in 0..n {
        let (rq, cq) = (q / cols, q % cols);
        let col = a.col_as_slice_mut(q);
        for (p, v) in col.iter_mut().enumerate().skip(q) {
            *v = table[(p / cols).abs_diff(rq) * cols + (p % cols).abs_diff(cq)];
        }
        col[q] += noise_variance;
    }
    (a, table)
}

fn offset_table(rows: usize, cols: usize, res: f64, f: impl Fn(f64) -> f64) -> Vec<f64> {
    (0..rows * cols)
        .map(|k| f(res * ((k / cols) as f64).hypot((k % cols) as f64)))
        .collect()
}

/// Validated training data: the maps as columns of an n x m matrix.
struct Problem {
    rows: usize,
    cols: usize,
    res: f64,
    n: usize,
    m: usize,
    /// Column-major n x m.
    y: Vec<f64>,
}

impl Problem {
    fn new<M: AsRef<[f64]>>(grid: &Grid, maps: &[M]) -> Result<Self, TrainError> {
        check_grid(grid)?;
        if maps.is_empty() {
            return Err(TrainError::NoMaps);
        }
        let n = grid.cells();
        let mut y = Vec::with_capacity(n * maps.len());
        for (map, values) in maps.iter().enumerate() {
            let values = values.as_ref();
            if values.len() != n {
                return Err(TrainError::WrongLength {
                    map,
                    expected: n,
                    actual: values.len(),
                });
            }
            if let Some((cell, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(TrainError::NonFinite { map, cell, value });
            }
            y.extend_from_slice(values);
        }
        Ok(Self {
            rows: grid.rows,
            cols: grid.cols,
            res: grid.resolution_m,
            n,
            m: maps.len(),
            y,
        })
    }

    /// Pooled sample variance of all values about their pooled mean: the scale of the bounds and
    /// starts.
    fn variance(&self) -> f64 {
        let len = self.y.len() as f64;
        let mean = self.y.iter().sum::<f64>() / len;
        self.y.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / len
    }

    /// Profiled LML, GLS mean and (optionally) the gradient in log parameters.
    ///
    /// The mean is GLS, c = sum_i 1^T A^-1 y_i / (m 1^T A^-1 1), rather than the pooled sample
    /// mean: GLS is the exact maximiser of the LML over c given theta, so (theta, c) is a joint
    /// maximum-likelihood estimate and, by the envelope theorem, the profiled gradient is the
    /// fixed-c formula with no dc/dtheta term. The sample mean weights strongly correlated cells
    /// as if independent; it is not the ML c and the gap grows with l / extent. Cost: one more
    /// right-hand side in the solve.
    fn evaluate(
        &self,
        kernel: &Kernel,
        noise_variance: f64,
        gradient: bool,
    ) -> Result<LmlEvaluation, EvalError> {
        let (n, m, cols) = (self.n, self.m, self.cols);
        let (a, k_table) = covariance(self.rows, cols, self.res, kernel, noise_variance);
        let llt = a.llt(Side::Lower).map_err(
            |faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }| {
                EvalError::NotPositiveDefinite(index)
            },
        )?;
        // The factor is a copy: free A before the inverse is allocated.
        drop(a);
        let l = llt.L();
        let log_det = 2.0 * (0..n).map(|i| l[(i, i)].ln()).sum::<f64>();

        // Z = A^-1 [y_1 .. y_m 1].
        let mut z =
            Mat::<f64>::from_fn(n, m + 1, |p, i| if i < m { self.y[i * n + p] } else { 1.0 });
        llt.solve_in_place(z.as_mut());
        let ones = z.col_as_slice(m).iter().sum::<f64>();
        let mean = (0..m)
            .map(|i| z.col_as_slice(i).iter().sum::<f64>())
            .sum::<f64>()
            / (m as f64 * ones);

        // alpha_i = A^-1 (y_i - c 1), stored cell-major so the pair loop below reads it in runs.
        let mut alpha = vec![0.0; n * m];
        let mut quad = 0.0;
        let w1 = z.col_as_slice(m);
        for i in 0..m {
            let zi = z.col_as_slice(i);
            let yi = &self.y[i * n..(i + 1) * n];
            for p in 0..n {
                let ap = zi[p] - mean * w1[p];
                alpha[p * m + i] = ap;
                quad += (yi[p] - mean) * ap;
            }
        }
        let value = -0.5 * quad
            - 0.5 * m as f64 * log_det
            - 0.5 * (m * n) as f64 * (2.0 * std::f64::consts::PI).ln();
        if !value.is_finite() {
            return Err(EvalError::NonFinite);
        }
        if !gradient {
            return Ok(LmlEvaluation {
                value,
                mean,
                gradient: [f64::NAN; 3],
            });
        }

        // dLML/dtheta_j = 1/2 tr(W dA/dtheta_j), W = sum_i alpha_i alpha_i^T - m A^-1. Every
        // dA/dtheta_j is a function of the cell offset only (or the identity), so W's entries are
        // summed per offset once and contracted with each derivative table.
        let inv = llt.inverse();
        let mf = m as f64;
        let mut w_offset = vec![0.0; self.rows * cols];
        let mut w_trace = 0.0;
        for q in 0..n {
            let (rq, cq) = (q / cols, q % cols);
            let aq = &alpha[q * m..(q + 1) * m];
            let inv_q = inv.col_as_slice(q);
            let wqq = aq.iter().map(|v| v * v).sum::<f64>() - mf * inv_q[q];
            w_trace += wqq;
            w_offset[0] += wqq;
            for p in q + 1..n {
                let ap = &alpha[p * m..(p + 1) * m];
                let s: f64 = ap.iter().zip(aq).map(|(u, v)| u * v).sum();
                // Off-diagonal pairs appear twice in the trace.
                w_offset[(p / cols).abs_diff(rq) * cols + (p % cols).abs_diff(cq)] +=
                    2.0 * (s - mf * inv_q[p]);
            }
        }
        let dl_table = offset_table(self.rows, cols, self.res, |d| kernel.dlog_length_scale(d));
        let contract = |t: &[f64]| 0.5 * w_offset.iter().zip(t).map(|(w, v)| w * v).sum::<f64>();
        // dK/dlog sf^2 = K; dA/dlog sn^2 = sn^2 I.
        let gradient = [
            contract(&dl_table),
            contract(&k_table),
            0.5 * noise_variance * w_trace,
        ];
        if gradient.iter().any(|g| !g.is_finite()) {
            return Err(EvalError::NonFinite);
        }
        Ok(LmlEvaluation {
            value,
            mean,
            gradient,
        })
    }
}

#[derive(Debug)]
enum EvalError {
    NotPositiveDefinite(usize),
    NonFinite,
}

impl EvalError {
    fn into_train_error(self) -> TrainError {
        match self {
            EvalError::NotPositiveDefinite(index) => TrainError::NotPositiveDefinite { index },
            EvalError::NonFinite => TrainError::NonFiniteLikelihood,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const KINDS: [KernelKind; 3] = [
        KernelKind::Matern32,
        KernelKind::Matern52,
        KernelKind::SquaredExponential,
    ];

    #[test]
    fn offset_covariance_matches_kernel_gram() {
        let grid = Grid::new(4, 6, 0.6, -1.0, 2.0);
        for kind in KINDS {
            let k = Kernel::new(kind, 1.1, 0.9);
            let (a, _) = covariance(grid.rows, grid.cols, grid.resolution_m, &k, 0.3);
            let c = grid.centres();
            let gram = k.gram(&c, &c);
            for q in 0..grid.cells() {
                for p in q..grid.cells() {
                    let want = gram[(p, q)] + if p == q { 0.3 } else { 0.0 };
                    assert!((a[(p, q)] - want).abs() < 1e-14, "{kind:?} ({p}, {q})");
                }
            }
        }
    }

    /// The LML written out directly: dense gram from the cell centres, explicit solves, mean fixed.
    fn direct_lml(grid: &Grid, maps: &[Vec<f64>], k: &Kernel, sn2: f64, c: f64) -> f64 {
        let x = grid.centres();
        let n = x.len();
        let mut a = k.gram(&x, &x);
        for i in 0..n {
            a[(i, i)] += sn2;
        }
        let llt = a.llt(Side::Lower).unwrap();
        let log_det: f64 = (0..n).map(|i| 2.0 * llt.L()[(i, i)].ln()).sum();
        let mut total = 0.0;
        for y in maps {
            let r = Mat::<f64>::from_fn(n, 1, |p, _| y[p] - c);
            let alpha = llt.solve(&r);
            let quad: f64 = (0..n).map(|p| r[(p, 0)] * alpha[(p, 0)]).sum();
            total +=
                -0.5 * quad - 0.5 * log_det - 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
        }
        total
    }

    #[test]
    fn lml_matches_direct_formula_and_gls_mean_maximises_it() {
        let grid = Grid::new(5, 7, 0.5, 0.0, 0.0);
        let truth = Kernel::new(KernelKind::Matern32, 1.2, 1.5);
        let maps = sample_gp_maps(&grid, &truth, 0.1, 3.0, 3, 11).unwrap();
        let k = Kernel::new(KernelKind::Matern52, 0.8, 0.7);
        let e = log_marginal_likelihood(&grid, &maps, &k, 0.25).unwrap();
        let direct = direct_lml(&grid, &maps, &k, 0.25, e.mean);
        assert!(
            (e.value - direct).abs() < 1e-9 * direct.abs(),
            "{} vs {direct}",
            e.value
        );
        // The LML is a concave parabola in c: the GLS mean must beat both neighbours.
        for dc in [-1e-3, 1e-3] {
            assert!(direct_lml(&grid, &maps, &k, 0.25, e.mean + dc) < direct);
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let grid = Grid::new(6, 7, 0.5, 0.0, 0.0);
        let truth = Kernel::new(KernelKind::Matern32, 1.0, 1.2);
        let maps = sample_gp_maps(&grid, &truth, 0.05, -2.0, 3, 5).unwrap();
        for kind in KINDS {
            // Away from the optimum so every component is clearly non-zero.
            let x = [1.6f64.ln(), 0.6f64.ln(), 0.3f64.ln()];
            let at = |x: [f64; 3]| {
                let k = Kernel::new(kind, x[0].exp(), x[1].exp());
                log_marginal_likelihood(&grid, &maps, &k, x[2].exp()).unwrap()
            };
            let g = at(x).gradient;
            let h = 1e-5;
            for j in 0..3 {
                let (mut up, mut dn) = (x, x);
                up[j] += h;
                dn[j] -= h;
                let fd = (at(up).value - at(dn).value) / (2.0 * h);
                assert!(
                    (fd - g[j]).abs() < 1e-6 * g[j].abs().max(1.0),
                    "{kind:?} component {j}: analytic {} vs finite difference {fd}",
                    g[j]
                );
                assert!(
                    g[j].abs() > 0.1,
                    "{kind:?} component {j} too small to test: {}",
                    g[j]
                );
            }
        }
    }

    #[test]
    fn recovers_known_hyperparameters() {
        // Tolerances: over 200 seeds of this exact set-up (`study::estimator_spread`) the
        // estimates are unbiased with relative sd 4.5 % (l), 9.8 % (sf^2), 5.5 % (sn^2) and sd
        // 0.15 for the mean; each bound is about 3 sd, so a correct fitter passes for ~99.7 % of
        // seeds, while a wrong gradient or a stalled optimiser lands far outside.
        let grid = Grid::new(20, 20, 0.75, 0.0, 0.0);
        let truth = Kernel::new(KernelKind::Matern32, 2.75, 1.8);
        let maps = sample_gp_maps(&grid, &truth, 0.05, 0.5, 8, 2017).unwrap();
        let fit = fit_gp(&grid, &maps, KernelKind::Matern32, &FitOptions::default()).unwrap();
        assert!(fit.converged, "{fit:?}");
        let rel = |est: f64, want: f64| (est - want).abs() / want;
        assert!(rel(fit.length_scale_m, 2.75) < 0.15, "{fit:?}");
        assert!(rel(fit.signal_variance, 1.8) < 0.3, "{fit:?}");
        assert!(rel(fit.noise_variance, 0.05) < 0.18, "{fit:?}");
        assert!((fit.mean - 0.5).abs() < 0.5, "{fit:?}");

        // The optimiser must do at least as well as the truth, and sit at a stationary point.
        let at_truth = log_marginal_likelihood(&grid, &maps, &truth, 0.05).unwrap();
        assert!(
            fit.log_marginal_likelihood >= at_truth.value,
            "{fit:?} vs {at_truth:?}"
        );
        let at_fit =
            log_marginal_likelihood(&grid, &maps, &fit.to_kernel(), fit.noise_variance).unwrap();
        let tol = 1e-7 * (grid.cells() * maps.len()) as f64;
        assert!(at_fit.gradient.iter().all(|g| g.abs() <= tol), "{at_fit:?}");
    }

    #[test]
    fn fit_starts_from_the_given_initial_point() {
        let grid = Grid::new(8, 8, 1.0, 0.0, 0.0);
        let truth = Kernel::new(KernelKind::SquaredExponential, 2.0, 1.0);
        let maps = sample_gp_maps(&grid, &truth, 0.1, 0.0, 2, 3).unwrap();
        let opts = FitOptions {
            initial: Some(GpHyperparameters {
                length_scale_m: 2.0,
                signal_variance: 1.0,
                noise_variance: 0.1,
            }),
            max_iterations: 0,
            ..FitOptions::default()
        };
        // With no iterations allowed every start stays put and the best start is reported: the
        // true parameters beat the generic starts, so the fit must be the initial point.
        let fit = fit_gp(&grid, &maps, KernelKind::SquaredExponential, &opts).unwrap();
        let at_init = log_marginal_likelihood(&grid, &maps, &truth, 0.1).unwrap();
        assert_eq!(fit.iterations, 0);
        assert!(!fit.converged);
        assert!(
            (fit.log_marginal_likelihood - at_init.value).abs() < 1e-9,
            "{fit:?}"
        );
        assert!((fit.length_scale_m - 2.0).abs() < 1e-12, "{fit:?}");
        assert!((fit.noise_variance - 0.1).abs() < 1e-12, "{fit:?}");
    }

    #[test]
    fn threading_does_not_change_the_fit() {
        let grid = Grid::new(7, 9, 1.0, 0.0, 0.0);
        let truth = Kernel::new(KernelKind::Matern52, 2.5, 1.0);
        let maps = sample_gp_maps(&grid, &truth, 0.2, 1.0, 2, 8).unwrap();
        let kind = KernelKind::Matern52;
        let par = fit_gp(&grid, &maps, kind, &FitOptions::default()).unwrap();
        let seq = FitOptions {
            parallel: false,
            ..FitOptions::default()
        };
        assert_eq!(par, fit_gp(&grid, &maps, kind, &seq).unwrap());
    }

    #[test]
    fn samples_are_reproducible_and_have_the_model_covariance() {
        let grid = Grid::new(3, 3, 1.0, 0.0, 0.0);
        let k = Kernel::new(KernelKind::Matern32, 1.5, 2.0);
        let a = sample_gp_maps(&grid, &k, 0.5, 1.0, 4000, 9).unwrap();
        assert_eq!(a, sample_gp_maps(&grid, &k, 0.5, 1.0, 4000, 9).unwrap());
        assert_ne!(a, sample_gp_maps(&grid, &k, 0.5, 1.0, 4000, 10).unwrap());
        assert_eq!(a.len(), 4000);
        // Centre cell (4) and its east neighbour (5): var = sf^2 + sn^2 = 2.5, cov = k(1 m).
        let m = a.len() as f64;
        let mean4 = a.iter().map(|y| y[4]).sum::<f64>() / m;
        let var4 = a.iter().map(|y| (y[4] - 1.0).powi(2)).sum::<f64>() / m;
        let cov45 = a.iter().map(|y| (y[4] - 1.0) * (y[5] - 1.0)).sum::<f64>() / m;
        // Standard errors: sd/sqrt(m) for the mean, var*sqrt(2/m) for the variance, and at most
        // var*sqrt(2/m) for the covariance; 4 of them.
        let se = 2.5 * (2.0 / m).sqrt();
        assert!((mean4 - 1.0).abs() < 4.0 * (2.5 / m).sqrt(), "{mean4}");
        assert!((var4 - 2.5).abs() < 4.0 * se, "{var4}");
        assert!(
            (cov45 - k.eval(1.0)).abs() < 4.0 * se,
            "{cov45} vs {}",
            k.eval(1.0)
        );
        assert!(
            sample_gp_maps(&grid, &k, 0.5, 1.0, 0, 9)
                .unwrap()
                .is_empty()
        );
    }

    #[test]
    fn toml_snippet_round_trips_through_the_config() {
        let fit = GpFit {
            kernel: KernelKind::Matern52,
            length_scale_m: 2.0,
            signal_variance: 1.8221188003905089,
            noise_variance: 1e-7,
            mean: -0.25,
            log_marginal_likelihood: -123.5,
            iterations: 12,
            evaluations: 15,
            converged: true,
        };
        let snippet = fit.to_toml();
        let base = terrain_config::PAPER_SIM_TOML;
        let start = base.find("[gp]").unwrap();
        let end = start + base[start..].find("\n[sensor]").unwrap();
        let text = format!("{}{}{}", &base[..start], snippet, &base[end..]);
        let config = terrain_config::Config::from_toml_str(&text, "snippet").unwrap();
        assert_eq!(config.gp, fit.to_gp_config());
        for (kind, name) in [
            (KernelKind::Matern32, "\"matern32\""),
            (KernelKind::SquaredExponential, "\"squared-exponential\""),
        ] {
            let s = GpFit {
                kernel: kind,
                ..fit.clone()
            }
            .to_toml();
            assert!(s.contains(&format!("kernel = {name}\n")), "{s}");
        }
    }

    #[test]
    fn bad_inputs_give_typed_errors() {
        let grid = Grid::new(2, 3, 1.0, 0.0, 0.0);
        let kind = KernelKind::Matern32;
        let opts = FitOptions::default();
        let good = vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
        let none: [Vec<f64>; 0] = [];
        assert_eq!(fit_gp(&grid, &none, kind, &opts), Err(TrainError::NoMaps));
        assert_eq!(
            fit_gp(&grid, &[good.clone(), vec![1.0; 5]], kind, &opts),
            Err(TrainError::WrongLength {
                map: 1,
                expected: 6,
                actual: 5
            })
        );
        let mut bad = good.clone();
        bad[4] = f64::NAN;
        match fit_gp(&grid, &[good.clone(), good.clone(), bad], kind, &opts) {
            Err(TrainError::NonFinite {
                map: 2,
                cell: 4,
                value,
            }) => assert!(value.is_nan()),
            other => panic!("{other:?}"),
        }
        let mut bad = good.clone();
        bad[0] = f64::INFINITY;
        assert!(matches!(
            fit_gp(&grid, &[bad], kind, &opts),
            Err(TrainError::NonFinite {
                map: 0,
                cell: 0,
                ..
            })
        ));
        assert_eq!(
            fit_gp(&grid, &[vec![2.5; 6], vec![2.5; 6]], kind, &opts),
            Err(TrainError::ConstantMaps)
        );
        for g in [
            Grid::new(0, 3, 1.0, 0.0, 0.0),
            Grid::new(2, 3, -1.0, 0.0, 0.0),
        ] {
            assert!(matches!(
                fit_gp(&g, std::slice::from_ref(&good), kind, &opts),
                Err(TrainError::InvalidGrid { .. })
            ));
        }
        let zero_l = FitOptions {
            initial: Some(GpHyperparameters {
                length_scale_m: 0.0,
                signal_variance: 1.0,
                noise_variance: 1.0,
            }),
            ..FitOptions::default()
        };
        assert!(matches!(
            fit_gp(&grid, std::slice::from_ref(&good), kind, &zero_l),
            Err(TrainError::InvalidParameter { .. })
        ));
        let k = Kernel::new(kind, 1.0, 1.0);
        assert!(matches!(
            log_marginal_likelihood(&grid, std::slice::from_ref(&good), &k, 0.0),
            Err(TrainError::InvalidParameter {
                name: "noise_variance",
                ..
            })
        ));
        assert!(matches!(
            sample_gp_maps(&grid, &k, f64::NAN, 0.0, 1, 0),
            Err(TrainError::InvalidParameter { .. })
        ));
        // Zero signal and zero noise: singular.
        let flat = Kernel::new(kind, 1.0, 0.0);
        assert!(matches!(
            sample_gp_maps(&grid, &flat, 0.0, 0.0, 1, 0),
            Err(TrainError::NotPositiveDefinite { .. })
        ));
    }
}
/// Slow studies behind the test tolerances and the performance figure; run with
/// `cargo test --release -p terrain-mapping --lib gp_train::study -- --ignored --nocapture`.
#[cfg(test)]
mod study {
    use super::*;

    /// Sampling distribution of the estimates in `recovers_known_hyperparameters`'s set-up over
    /// 200 seeds. Measured: relative bias under 1 % for all three, relative standard deviations
    /// 4.5 % (l), 9.8 % (sf^2), 5.5 % (sn^2); mean error sd 0.15; all 200 fits converged and beat
    /// the true parameters' LML.
    #[test]
    #[ignore]
    fn estimator_spread() {
        let grid = Grid::new(20, 20, 0.75, 0.0, 0.0);
        let truth = Kernel::new(KernelKind::Matern32, 2.75, 1.8);
        let mut rows = Vec::new();
        for seed in 0..200u64 {
            let maps = sample_gp_maps(&grid, &truth, 0.05, 0.5, 8, 1000 + seed).unwrap();
            let fit = fit_gp(&grid, &maps, KernelKind::Matern32, &FitOptions::default()).unwrap();
            let at_truth = log_marginal_likelihood(&grid, &maps, &truth, 0.05).unwrap();
            assert!(fit.converged && fit.log_marginal_likelihood >= at_truth.value);
            rows.push([
                fit.length_scale_m / 2.75 - 1.0,
                fit.signal_variance / 1.8 - 1.0,
                fit.noise_variance / 0.05 - 1.0,
                fit.mean - 0.5,
            ]);
        }
        let k = rows.len() as f64;
        for (j, name) in ["l", "sf2", "sn2", "mean"].iter().enumerate() {
            let m = rows.iter().map(|r| r[j]).sum::<f64>() / k;
            let sd = (rows.iter().map(|r| (r[j] - m).powi(2)).sum::<f64>() / (k - 1.0)).sqrt();
            println!("{name}: bias {m:+.4} sd {sd:.4}");
            // A biased estimator or a broken optimiser shows up as a bias of several sd/sqrt(k).
            assert!(
                m.abs() < 4.0 * sd / k.sqrt() + 0.01,
                "{name}: bias {m} sd {sd}"
            );
        }
    }

    /// The paper's set-up: 4 maps of 40 x 40 cells at 0.75 m.
    #[test]
    #[ignore]
    fn paper_grid_fit_time() {
        let grid = Grid::new(40, 40, 0.75, -14.25, -14.25);
        let truth = Kernel::new(KernelKind::Matern32, 2.75, 1.82);
        let maps = sample_gp_maps(&grid, &truth, 0.05, 0.5, 4, 1).unwrap();
        for parallel in [true, false] {
            let opts = FitOptions {
                parallel,
                ..FitOptions::default()
            };
            let t = std::time::Instant::now();
            let fit = fit_gp(&grid, &maps, KernelKind::Matern32, &opts).unwrap();
            let dt = t.elapsed();
            println!("parallel {parallel}: {dt:?}, {fit:?}");
            assert!(fit.converged);
        }
    }
}
