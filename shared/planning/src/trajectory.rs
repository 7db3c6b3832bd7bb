//! Minimum-derivative polynomial trajectories (Richter, Bry, Roy 2013).
//!
//! A trajectory through `N >= 2` waypoints is `N - 1` polynomial segments per axis. The
//! integral of the squared `r`-th derivative (summed over segments and axes) is minimised in
//! closed form with Richter's unconstrained QP: every segment is parametrised by the
//! derivatives `0..K` (`K = coeffs / 2`) at its two end vertices, so continuity holds by
//! construction and only the free vertex derivatives are solved for, once, for all three axes.
//!
//! # Conventions
//!
//! * **Normalised time.** Segment `i` lasts `T_i` seconds and is stored as
//!   `p_i(tau) = sum_k c_k tau^k` with `tau = (t - t_i) / T_i` in `[0, 1]`, so
//!   `d^m p / dt^m = T_i^-m d^m p / dtau^m`. Degree-11 monomials in raw seconds are hopelessly
//!   ill-conditioned over a 60 s segment; on `[0, 1]` they are not.
//! * **Coefficient layout** ([`Trajectory::coefficients`]): one flat slice, segment-major, then
//!   axis (x, y, z), then ascending power: `c[(seg * 3 + axis) * coeffs + k]`.
//!   [`Trajectory::coefficients_seconds`] gives the same layout in local seconds
//!   (`c_k / T_i^k`, the mav_trajectory_generation convention).
//! * **Vertex constraints.** Positions are fixed at every waypoint. At the first and last
//!   waypoint derivatives `1..=min(4, K - 1)` are fixed to zero (start and end at rest); any
//!   higher ones up to `K - 1` are free there. At interior waypoints derivatives `1..K` are free
//!   and continuous.
//! * **Accuracy.** The Hermite and cost matrices are built exactly (integer arithmetic) and
//!   rounded once; the solve works in per-vertex time-scaled unknowns. What remains is the
//!   monomial basis itself: a segment start is exact (`c_0` is the waypoint), but at `tau = 1`
//!   a degree-11 segment amplifies rounding by ~3.5e4, so segment ends and continuity hold to
//!   ~1e-11 relative in position and ~1e-8 in the 4th derivative for ordinary paths, a few
//!   digits less when very short and very long segments meet.

use std::sync::OnceLock;

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

/// Largest supported coefficient count per axis (degree 13). The monomial basis on `[0, 1]`
/// loses about a digit per extra degree at `tau = 1`; past this, end derivatives would carry
/// relative errors above ~1e-7.
pub const MAX_COEFFS: usize = 14;
/// Largest supported minimised derivative order; above 6 the problem with four fixed end
/// derivatives is no longer guaranteed to have a unique minimiser.
pub const MAX_DERIVATIVE: usize = 6;
/// Shortest segment time produced by [`segment_time`], as in mav_trajectory_generation.
pub const MIN_SEGMENT_TIME_S: f64 = 0.01;
/// Derivatives `1..=4` are pinned to zero at the ends (start and end at rest).
const FIXED_END_DERIVATIVES: usize = 4;
/// Guards [`Trajectory::sample`] against absurd sample counts (memory exhaustion).
pub const MAX_SAMPLES: usize = 10_000_000;
/// The heuristic's empirical constant ("magic fabian constant").
const NFABIAN_CONSTANT: f64 = 6.5;
const NOT_FREE: usize = usize::MAX;

/// Errors from building or evaluating a trajectory.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    #[error("need at least 2 waypoints, got {got}")]
    TooFewWaypoints { got: usize },
    #[error("waypoint {index} has a non-finite coordinate")]
    NonFiniteWaypoint { index: usize },
    #[error("expected {expected} segment times (one per segment), got {got}")]
    SegmentTimeCount { expected: usize, got: usize },
    #[error("segment time {index} is {value} s; it must be finite and positive")]
    InvalidSegmentTime { index: usize, value: f64 },
    #[error("minimised derivative order {derivative} is outside 1..={max}")]
    InvalidDerivative { derivative: usize, max: usize },
    #[error(
        "{coeffs} coefficients per axis: need an even count in {min}..={max} \
         for derivative order {derivative}"
    )]
    InvalidCoeffs {
        coeffs: usize,
        derivative: usize,
        min: usize,
        max: usize,
    },
    #[error("{name} is {value}; it must be finite and positive")]
    InvalidLimit { name: &'static str, value: f64 },
    #[error("sample interval {dt} s must be finite, positive and give at most {max} samples")]
    InvalidSampleInterval { dt: f64, max: usize },
    #[error("expected {expected} polynomial coefficients, got {got}")]
    CoefficientCount { expected: usize, got: usize },
    #[error("a polynomial coefficient is not finite")]
    NonFiniteCoefficient,
    #[error("the derivative-cost matrix is numerically singular")]
    Singular,
    #[error("the solution is not finite (coordinates or segment times too extreme)")]
    NonFiniteSolution,
}

/// Polynomial shape, cost and the reference limits of the segment-time heuristic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryOptions {
    /// Coefficients per axis and segment (degree + 1): even, `>= 2 * derivative`,
    /// `<= MAX_COEFFS`. 12 (degree 11) is the paper preset.
    pub coeffs: usize,
    /// Minimised derivative order: 2 = acceleration (authors' code), 4 = snap (paper text).
    pub derivative: usize,
    /// Reference speed `v` of the segment-time heuristic (m/s).
    pub max_speed_mps: f64,
    /// Reference acceleration `a` of the segment-time heuristic (m/s^2).
    pub max_accel_mps2: f64,
}

impl TrajectoryOptions {
    /// The paper preset: degree 11, minimum acceleration, 5 m/s, 3 m/s^2.
    pub const PAPER: Self = Self {
        coeffs: 12,
        derivative: 2,
        max_speed_mps: 5.0,
        max_accel_mps2: 3.0,
    };

    /// Checks the polynomial shape (`coeffs`, `derivative`).
    pub fn validate_shape(&self) -> Result<(), TrajectoryError> {
        validate_shape(self.coeffs, self.derivative)
    }

    /// Checks the heuristic's reference speed and acceleration.
    pub fn validate_limits(&self) -> Result<(), TrajectoryError> {
        positive("max_speed_mps", self.max_speed_mps)?;
        positive("max_accel_mps2", self.max_accel_mps2)
    }
}

impl Default for TrajectoryOptions {
    fn default() -> Self {
        Self::PAPER
    }
}

fn validate_shape(coeffs: usize, derivative: usize) -> Result<(), TrajectoryError> {
    if !(1..=MAX_DERIVATIVE).contains(&derivative) {
        return Err(TrajectoryError::InvalidDerivative {
            derivative,
            max: MAX_DERIVATIVE,
        });
    }
    let min = 2 * derivative;
    if !coeffs.is_multiple_of(2) || !(min..=MAX_COEFFS).contains(&coeffs) {
        return Err(TrajectoryError::InvalidCoeffs {
            coeffs,
            derivative,
            min,
            max: MAX_COEFFS,
        });
    }
    Ok(())
}

fn positive(name: &'static str, value: f64) -> Result<(), TrajectoryError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(TrajectoryError::InvalidLimit { name, value })
    }
}

/// Segment time of mav_trajectory_generation's "Nfabian" estimate:
/// `t = (2 d / v) (1 + 6.5 (v / a) exp(-2 d / v))`, at least [`MIN_SEGMENT_TIME_S`].
///
/// Returns NaN unless `distance_m` is finite and non-negative and both limits are finite and
/// positive, so a bad value cannot silently turn into the minimum time.
pub fn segment_time(distance_m: f64, max_speed_mps: f64, max_accel_mps2: f64) -> f64 {
    let valid = distance_m.is_finite()
        && distance_m >= 0.0
        && max_speed_mps.is_finite()
        && max_speed_mps > 0.0
        && max_accel_mps2.is_finite()
        && max_accel_mps2 > 0.0;
    if !valid {
        return f64::NAN;
    }
    let cruise = 2.0 * distance_m / max_speed_mps;
    let t = cruise * (1.0 + NFABIAN_CONSTANT * max_speed_mps / max_accel_mps2 * (-cruise).exp());
    t.max(MIN_SEGMENT_TIME_S)
}

/// [`segment_time`] for every consecutive waypoint pair (Euclidean distance).
pub fn segment_times(
    waypoints: &[[f64; 3]],
    opts: &TrajectoryOptions,
) -> Result<Vec<f64>, TrajectoryError> {
    validate_waypoints(waypoints)?;
    opts.validate_limits()?;
    Ok(waypoints
        .windows(2)
        .map(|w| {
            let d = distance(&w[0], &w[1]);
            segment_time(d, opts.max_speed_mps, opts.max_accel_mps2)
        })
        .collect())
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (dx, dy, dz) = (b[0] - a[0], b[1] - a[1], b[2] - a[2]);
    (dx * dx + dy * dy + dz * dz).sqrt()
}

fn validate_waypoints(waypoints: &[[f64; 3]]) -> Result<(), TrajectoryError> {
    if waypoints.len() < 2 {
        return Err(TrajectoryError::TooFewWaypoints {
            got: waypoints.len(),
        });
    }
    match waypoints
        .iter()
        .position(|w| w.iter().any(|c| !c.is_finite()))
    {
        Some(index) => Err(TrajectoryError::NonFiniteWaypoint { index }),
        None => Ok(()),
    }
}

fn validate_times(times_s: &[f64], segments: usize) -> Result<(), TrajectoryError> {
    if times_s.len() != segments {
        return Err(TrajectoryError::SegmentTimeCount {
            expected: segments,
            got: times_s.len(),
        });
    }
    match times_s.iter().position(|t| !(t.is_finite() && *t > 0.0)) {
        Some(index) => Err(TrajectoryError::InvalidSegmentTime {
            index,
            value: times_s[index],
        }),
        None => Ok(()),
    }
}

/// `k! / (k - m)!`, the factor the `m`-th derivative puts on `tau^k`; zero when `m > k`.
/// Exact in f64 for every size used here.
fn falling(k: usize, m: usize) -> f64 {
    if m > k {
        return 0.0;
    }
    ((k - m + 1)..=k).fold(1.0, |acc, i| acc * i as f64)
}

/// Matrices that depend only on `(coeffs, derivative)`, all in normalised time.
#[derive(Debug)]
struct Basis {
    coeffs: usize,
    derivative: usize,
    /// Row-major `coeffs x coeffs`: polynomial coefficients from the normalised end derivatives
    /// `[d_0(0) .. d_{K-1}(0), d_0(1) .. d_{K-1}(1)]` (the inverse of Richter's `A`).
    hermite: Vec<f64>,
    /// Row-major `coeffs x coeffs`: `hermite^T Q hermite`, the unit-duration segment cost as a
    /// quadratic form in the normalised end derivatives.
    cost: Vec<f64>,
}

/// Product of integer polynomials (ascending powers).
fn poly_mul(a: &[i128], b: &[i128]) -> Vec<i128> {
    let mut out = vec![0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

fn poly_pow(a: &[i128], e: usize) -> Vec<i128> {
    (0..e).fold(vec![1], |acc, _| poly_mul(&acc, a))
}

fn binomial(n: usize, k: usize) -> i128 {
    (0..k).fold(1, |acc, i| acc * (n - i) as i128 / (i + 1) as i128)
}

fn falling_int(k: usize, m: usize) -> i128 {
    if m > k {
        return 0;
    }
    ((k - m + 1)..=k).fold(1, |acc, i| acc * i as i128)
}

impl Basis {
    /// Exact construction in integer arithmetic. Inverting the Hermite matrix or forming
    /// `hermite^T Q hermite` in f64 cancels catastrophically (degree 11 already loses ~8
    /// digits), so both are formed exactly and rounded once.
    fn new(coeffs: usize, derivative: usize) -> Result<Self, TrajectoryError> {
        let n = coeffs;
        let k = n / 2;
        // Two-point Taylor interpolation: `j!` times the basis polynomial of the j-th
        // derivative at tau = 0 is `tau^j (1 - tau)^K sum_{s < K - j} C(K - 1 + s, s) tau^s`,
        // and at tau = 1 it is `(tau - 1)^j tau^K sum_{s < K - j} C(K - 1 + s, s) (1 - tau)^s`.
        let one_minus = [1, -1];
        let mut columns: Vec<Vec<i128>> = Vec::with_capacity(n);
        for j in 0..k {
            let series: Vec<i128> = (0..k - j).map(|s| binomial(k - 1 + s, s)).collect();
            let mut monomial = vec![0; j + 1];
            monomial[j] = 1;
            let p = poly_mul(&poly_mul(&monomial, &poly_pow(&one_minus, k)), &series);
            columns.push(p);
        }
        for j in 0..k {
            let mut series = vec![0; k - j];
            for s in 0..k - j {
                for (i, c) in poly_pow(&one_minus, s).iter().enumerate() {
                    series[i] += binomial(k - 1 + s, s) * c;
                }
            }
            let mut monomial = vec![0; k + 1];
            monomial[k] = 1;
            let p = poly_mul(&poly_mul(&poly_pow(&[-1, 1], j), &monomial), &series);
            columns.push(p);
        }
        let factorial = |a: usize| falling(a % k, a % k);
        let mut hermite = vec![0.0; n * n];
        for (a, column) in columns.iter().enumerate() {
            for (row, &c) in column.iter().enumerate().take(n) {
                hermite[row * n + a] = c as f64 / factorial(a);
            }
        }
        // Unit cost: integral over [0, 1] of the product of r-th derivatives. With
        // L = lcm(1..2n), L / (m + 1) is an integer, so the integral is (integer) / L.
        let r = derivative;
        let lcm = (1..2 * n as i128).fold(1_i128, |l, i| l / gcd(l, i) * i);
        let derivs: Vec<Vec<i128>> = columns
            .iter()
            .map(|p| {
                (r..p.len().min(n))
                    .map(|i| falling_int(i, r) * p[i])
                    .collect()
            })
            .collect();
        let overflow = TrajectoryError::NonFiniteSolution;
        let mut cost = vec![0.0; n * n];
        for a in 0..n {
            for b in a..n {
                let mut num: i128 = 0;
                for (i, x) in derivs[a].iter().enumerate() {
                    for (j, y) in derivs[b].iter().enumerate() {
                        let term = x
                            .checked_mul(*y)
                            .and_then(|t| t.checked_mul(lcm / (i + j + 1) as i128))
                            .ok_or(overflow.clone())?;
                        num = num.checked_add(term).ok_or(overflow.clone())?;
                    }
                }
                let value = num as f64 / (lcm as f64 * factorial(a) * factorial(b));
                cost[a * n + b] = value;
                cost[b * n + a] = value;
            }
        }
        Ok(Self {
            coeffs,
            derivative,
            hermite,
            cost,
        })
    }
}

fn gcd(mut a: i128, mut b: i128) -> i128 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

/// The basis for a validated shape, built once per process.
fn basis(coeffs: usize, derivative: usize) -> Result<&'static Basis, TrajectoryError> {
    const SLOTS: usize = (MAX_COEFFS / 2) * MAX_DERIVATIVE;
    static BASES: [OnceLock<Result<Basis, TrajectoryError>>; SLOTS] =
        [const { OnceLock::new() }; SLOTS];
    validate_shape(coeffs, derivative)?;
    let slot = (coeffs / 2 - 1) * MAX_DERIVATIVE + derivative - 1;
    BASES[slot]
        .get_or_init(|| Basis::new(coeffs, derivative))
        .as_ref()
        .map_err(Clone::clone)
}

/// Gauss-Legendre nodes and weights on `[0, 1]` with `m` points (exact to degree `2m - 1`),
/// built once per process.
fn gauss_legendre(m: usize) -> &'static [(f64, f64)] {
    static RULES: [OnceLock<Vec<(f64, f64)>>; MAX_COEFFS + 1] =
        [const { OnceLock::new() }; MAX_COEFFS + 1];
    RULES[m.min(MAX_COEFFS)].get_or_init(|| {
        let m = m.min(MAX_COEFFS);
        (0..m)
            .map(|i| {
                // Newton on P_m from the usual cosine guess for the i-th root on [-1, 1].
                let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (m as f64 + 0.5)).cos();
                let mut dp = 1.0;
                for _ in 0..100 {
                    let (mut p0, mut p1) = (1.0, x);
                    for l in 2..=m {
                        let l = l as f64;
                        (p0, p1) = (p1, ((2.0 * l - 1.0) * x * p1 - (l - 1.0) * p0) / l);
                    }
                    dp = m as f64 * (x * p1 - p0) / (x * x - 1.0);
                    let step = p1 / dp;
                    x -= step;
                    if step.abs() < 1e-16 {
                        break;
                    }
                }
                let w = 2.0 / ((1.0 - x * x) * dp * dp);
                (0.5 * (1.0 - x), 0.5 * w)
            })
            .collect()
    })
}

/// Reusable trajectory builder: caches the `(coeffs, derivative)` matrices and the solver's
/// scratch space, so repeated builds (an optimiser loop) allocate only the result.
#[derive(Debug, Clone)]
pub struct TrajectorySolver {
    opts: TrajectoryOptions,
    basis: &'static Basis,
    /// Vertex-major, derivative-minor: index into the free unknowns, or [`NOT_FREE`].
    free_index: Vec<usize>,
    /// Per-vertex time scale: unknowns are `s_v^j * d_j` (metres) so that every unknown has
    /// the same units and magnitude range regardless of segment times.
    scales: Vec<f64>,
    system: Mat<f64>,
    rhs: Mat<f64>,
    /// Solved free unknowns, `free[i * 3 + axis]`.
    free: Vec<f64>,
}

impl TrajectorySolver {
    /// Validates the polynomial shape and precomputes its matrices. The speed and acceleration
    /// limits are only checked by [`Self::through`], which needs them.
    pub fn new(opts: &TrajectoryOptions) -> Result<Self, TrajectoryError> {
        opts.validate_shape()?;
        Ok(Self {
            opts: *opts,
            basis: basis(opts.coeffs, opts.derivative)?,
            free_index: Vec::new(),
            scales: Vec::new(),
            system: Mat::new(),
            rhs: Mat::new(),
            free: Vec::new(),
        })
    }

    /// The options this solver was built with.
    pub fn options(&self) -> &TrajectoryOptions {
        &self.opts
    }

    /// Minimum-derivative trajectory with segment times from [`segment_time`].
    pub fn through(&mut self, waypoints: &[[f64; 3]]) -> Result<Trajectory, TrajectoryError> {
        validate_waypoints(waypoints)?;
        self.opts.validate_limits()?;
        let mut times = [0.0; 8];
        let mut heap = Vec::new();
        let times: &mut [f64] = if waypoints.len() - 1 <= times.len() {
            &mut times[..waypoints.len() - 1]
        } else {
            heap.resize(waypoints.len() - 1, 0.0);
            &mut heap
        };
        for (t, w) in times.iter_mut().zip(waypoints.windows(2)) {
            *t = segment_time(
                distance(&w[0], &w[1]),
                self.opts.max_speed_mps,
                self.opts.max_accel_mps2,
            );
        }
        self.with_times(waypoints, times)
    }

    /// Minimum-derivative trajectory with explicit segment times (seconds, one per segment).
    pub fn with_times(
        &mut self,
        waypoints: &[[f64; 3]],
        times_s: &[f64],
    ) -> Result<Trajectory, TrajectoryError> {
        validate_waypoints(waypoints)?;
        validate_times(times_s, waypoints.len() - 1)?;
        self.solve_free(waypoints, times_s)?;
        let free = std::mem::take(&mut self.free);
        let result = self.build(waypoints, times_s, &free);
        self.free = free;
        result
    }

    /// Numbers the free unknowns and picks the per-vertex scales.
    fn prepare(&mut self, waypoints: &[[f64; 3]], times_s: &[f64]) -> usize {
        let n = waypoints.len();
        let k = self.basis.coeffs / 2;
        let fixed_end = FIXED_END_DERIVATIVES.min(k - 1);
        self.free_index.clear();
        let mut count = 0;
        for v in 0..n {
            let end = v == 0 || v + 1 == n;
            for j in 0..k {
                let fixed = j == 0 || (end && j <= fixed_end);
                if fixed {
                    self.free_index.push(NOT_FREE);
                } else {
                    self.free_index.push(count);
                    count += 1;
                }
            }
        }
        self.scales.clear();
        self.scales.extend((0..n).map(|v| match v {
            0 => times_s[0],
            v if v + 1 == n => times_s[v - 1],
            // Geometric mean halves the exponent range of (T / s)^j on either side.
            v => (times_s[v - 1] * times_s[v]).sqrt(),
        }));
        count
    }

    /// `(T / s_v)^j` for the 2K end derivatives of segment `seg`: converts the scaled vertex
    /// unknowns to the segment's normalised-time derivatives.
    fn segment_factors(&self, seg: usize, duration: f64, out: &mut [f64; MAX_COEFFS]) {
        let k = self.basis.coeffs / 2;
        for end in 0..2 {
            let ratio = duration / self.scales[seg + end];
            let mut f = 1.0;
            for j in 0..k {
                out[end * k + j] = f;
                f *= ratio;
            }
        }
    }

    /// Assembles and solves `R_ff x = -R_fp d_p` for all three axes; leaves `self.free`.
    fn solve_free(
        &mut self,
        waypoints: &[[f64; 3]],
        times_s: &[f64],
    ) -> Result<(), TrajectoryError> {
        let nf = self.prepare(waypoints, times_s);
        self.free.clear();
        if nf == 0 {
            return Ok(());
        }
        let n2 = self.basis.coeffs;
        let k = n2 / 2;
        let r = self.basis.derivative as i32;
        if self.system.nrows() == nf {
            self.system.fill(0.0);
            self.rhs.fill(0.0);
        } else {
            self.system = Mat::zeros(nf, nf);
            self.rhs = Mat::zeros(nf, 3);
        }
        let mut f = [0.0; MAX_COEFFS];
        for (seg, &duration) in times_s.iter().enumerate() {
            self.segment_factors(seg, duration, &mut f);
            // Integral over t of the squared r-th derivative = T^(1 - 2r) * (unit cost).
            let weight = duration.powi(1 - 2 * r);
            let base = seg * k;
            let (p0, p1) = (&waypoints[seg], &waypoints[seg + 1]);
            for a in 0..n2 {
                let ia = self.free_index[base + a];
                if ia == NOT_FREE {
                    continue;
                }
                let row = &self.basis.cost[a * n2..(a + 1) * n2];
                let wa = weight * f[a];
                for b in 0..n2 {
                    let g = wa * f[b] * row[b];
                    let ib = self.free_index[base + b];
                    if ib != NOT_FREE {
                        self.system[(ia, ib)] += g;
                    } else if b == k {
                        // A constant costs nothing, so each segment sees its positions as
                        // (0, p1 - p0): no cancellation of large or repeated coordinates. The
                        // other fixed unknowns are zero.
                        for axis in 0..3 {
                            self.rhs[(ia, axis)] -= g * (p1[axis] - p0[axis]);
                        }
                    }
                }
            }
        }
        let llt = self
            .system
            .llt(Side::Lower)
            .map_err(|_| TrajectoryError::Singular)?;
        llt.solve_in_place(self.rhs.as_mut());
        self.free.reserve(nf * 3);
        for i in 0..nf {
            for axis in 0..3 {
                self.free.push(self.rhs[(i, axis)]);
            }
        }
        Ok(())
    }

    /// Polynomial coefficients from the (solved or given) free unknowns.
    fn build(
        &self,
        waypoints: &[[f64; 3]],
        times_s: &[f64],
        free: &[f64],
    ) -> Result<Trajectory, TrajectoryError> {
        let n2 = self.basis.coeffs;
        let k = n2 / 2;
        let mut poly = vec![0.0; times_s.len() * 3 * n2];
        let mut f = [0.0; MAX_COEFFS];
        let mut d = [0.0; MAX_COEFFS];
        for (seg, &duration) in times_s.iter().enumerate() {
            self.segment_factors(seg, duration, &mut f);
            let (p0, p1) = (&waypoints[seg], &waypoints[seg + 1]);
            for axis in 0..3 {
                for a in 0..n2 {
                    // Relative to p0, as in the solve.
                    let x = match self.free_index[seg * k + a] {
                        NOT_FREE if a == k => p1[axis] - p0[axis],
                        NOT_FREE => 0.0,
                        i => free[i * 3 + axis],
                    };
                    d[a] = f[a] * x;
                }
                let out = &mut poly[(seg * 3 + axis) * n2..(seg * 3 + axis + 1) * n2];
                for (c, row) in out.iter_mut().zip(self.basis.hermite.chunks_exact(n2)) {
                    *c = row.iter().zip(&d[..n2]).map(|(h, x)| h * x).sum();
                }
                // Adding p0 back only moves c_0 (which was zero): the start is exact.
                out[0] = p0[axis];
            }
        }
        Trajectory::from_parts(
            self.basis.coeffs,
            self.basis.derivative,
            times_s.to_vec(),
            poly,
        )
        .map_err(|_| TrajectoryError::NonFiniteSolution)
    }
}

/// A piecewise-polynomial 3-D trajectory (see the module docs for the conventions).
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    coeffs: usize,
    derivative: usize,
    durations: Vec<f64>,
    /// Start time of every segment (cumulative durations).
    starts: Vec<f64>,
    duration: f64,
    /// `[(seg * 3 + axis) * coeffs + k]`, normalised time.
    poly: Vec<f64>,
}

impl Trajectory {
    /// Minimum-derivative trajectory through `waypoints` with heuristic segment times.
    /// For repeated builds reuse a [`TrajectorySolver`] instead.
    pub fn through(
        waypoints: &[[f64; 3]],
        opts: &TrajectoryOptions,
    ) -> Result<Self, TrajectoryError> {
        TrajectorySolver::new(opts)?.through(waypoints)
    }

    /// Minimum-derivative trajectory with explicit segment times (seconds).
    pub fn with_times(
        waypoints: &[[f64; 3]],
        times_s: &[f64],
        opts: &TrajectoryOptions,
    ) -> Result<Self, TrajectoryError> {
        TrajectorySolver::new(opts)?.with_times(waypoints, times_s)
    }

    /// Rebuilds a trajectory from its parts, e.g. after receiving it over IPC.
    /// `coefficients` uses the layout of [`Self::coefficients`] (normalised time);
    /// `derivative` is only used by [`Self::cost`].
    pub fn from_parts(
        coeffs: usize,
        derivative: usize,
        durations_s: Vec<f64>,
        coefficients: Vec<f64>,
    ) -> Result<Self, TrajectoryError> {
        validate_shape(coeffs, derivative)?;
        if durations_s.is_empty() {
            return Err(TrajectoryError::TooFewWaypoints { got: 1 });
        }
        validate_times(&durations_s, durations_s.len())?;
        let expected = durations_s.len() * 3 * coeffs;
        if coefficients.len() != expected {
            return Err(TrajectoryError::CoefficientCount {
                expected,
                got: coefficients.len(),
            });
        }
        if coefficients.iter().any(|c| !c.is_finite()) {
            return Err(TrajectoryError::NonFiniteCoefficient);
        }
        let mut starts = Vec::with_capacity(durations_s.len());
        let mut t = 0.0;
        for d in &durations_s {
            starts.push(t);
            t += d;
        }
        Ok(Self {
            coeffs,
            derivative,
            durations: durations_s,
            starts,
            duration: t,
            poly: coefficients,
        })
    }

    /// The same path flown `factor` times slower: every segment lasts `factor` times longer, so
    /// the position at `factor * t` is the original's at `t`, velocities are divided by
    /// `factor` and accelerations by `factor^2`. The coefficients are in normalised time and stay
    /// as they are. A factor that is not finite and positive, or that would make a duration
    /// infinite, gives an unchanged copy.
    pub fn time_scaled(&self, factor: f64) -> Trajectory {
        let scaled = self.duration * factor;
        if !(factor.is_finite() && factor > 0.0 && scaled.is_finite()) {
            return self.clone();
        }
        Trajectory {
            coeffs: self.coeffs,
            derivative: self.derivative,
            durations: self.durations.iter().map(|d| d * factor).collect(),
            starts: self.starts.iter().map(|s| s * factor).collect(),
            duration: scaled,
            poly: self.poly.clone(),
        }
    }

    /// Total duration (seconds).
    pub fn duration(&self) -> f64 {
        self.duration
    }

    /// Duration of every segment (seconds).
    pub fn segment_durations(&self) -> &[f64] {
        &self.durations
    }

    /// Number of segments (waypoints - 1).
    pub fn segment_count(&self) -> usize {
        self.durations.len()
    }

    /// Coefficients per axis and segment.
    pub fn coeffs_per_axis(&self) -> usize {
        self.coeffs
    }

    /// The derivative order whose squared integral [`Self::cost`] reports.
    pub fn cost_derivative(&self) -> usize {
        self.derivative
    }

    /// All coefficients in normalised time, `c[(seg * 3 + axis) * coeffs + k]` multiplies
    /// `tau^k` with `tau = (t - t_seg) / T_seg`.
    pub fn coefficients(&self) -> &[f64] {
        &self.poly
    }

    /// The same layout in local seconds: `c_k / T_seg^k` multiplies `(t - t_seg)^k`.
    /// Poorly conditioned for long segments; prefer [`Self::coefficients`] where possible.
    pub fn coefficients_seconds(&self) -> Vec<f64> {
        let n = self.coeffs;
        let mut out = self.poly.clone();
        for (seg, &duration) in self.durations.iter().enumerate() {
            let inv = 1.0 / duration;
            for axis in 0..3 {
                let mut s = 1.0;
                for c in &mut out[(seg * 3 + axis) * n..(seg * 3 + axis + 1) * n] {
                    *c *= s;
                    s *= inv;
                }
            }
        }
        out
    }

    /// Position at `t` seconds (clamped to `[0, duration]`; NaN gives NaN).
    pub fn position(&self, t: f64) -> [f64; 3] {
        self.derivative(0, t)
    }

    /// Velocity at `t` (m/s).
    pub fn velocity(&self, t: f64) -> [f64; 3] {
        self.derivative(1, t)
    }

    /// Acceleration at `t` (m/s^2).
    pub fn acceleration(&self, t: f64) -> [f64; 3] {
        self.derivative(2, t)
    }

    /// `order`-th time derivative at `t` (clamped to `[0, duration]`; NaN gives NaN). At a
    /// waypoint the later segment is used; orders `>= coeffs` are zero.
    pub fn derivative(&self, order: usize, t: f64) -> [f64; 3] {
        if t.is_nan() {
            return [f64::NAN; 3];
        }
        let (seg, tau) = self.locate(t);
        self.eval_segment(seg, order, tau)
    }

    /// Segment index and normalised time for `t`.
    fn locate(&self, t: f64) -> (usize, f64) {
        let last = self.durations.len() - 1;
        if t >= self.duration {
            return (last, 1.0);
        }
        let seg = self
            .starts
            .partition_point(|&s| s <= t)
            .saturating_sub(1)
            .min(last);
        let tau = ((t - self.starts[seg]) / self.durations[seg]).clamp(0.0, 1.0);
        (seg, tau)
    }

    fn eval_segment(&self, seg: usize, order: usize, tau: f64) -> [f64; 3] {
        let n = self.coeffs;
        if order >= n {
            return [0.0; 3];
        }
        let scale = self.durations[seg].powi(-(order as i32));
        let mut out = [0.0; 3];
        for (axis, o) in out.iter_mut().enumerate() {
            let c = &self.poly[(seg * 3 + axis) * n..(seg * 3 + axis + 1) * n];
            let mut acc = 0.0;
            for k in (order..n).rev() {
                acc = acc * tau + falling(k, order) * c[k];
            }
            *o = acc * scale;
        }
        out
    }

    /// Positions at `t = 0, dt, 2 dt, ...` up to the duration, including the end when it lands
    /// on it (within `1e-9 dt`, absorbing rounding such as `100 * 0.1 > 10`).
    pub fn sample(&self, dt: f64) -> Result<Vec<(f64, [f64; 3])>, TrajectoryError> {
        let mut out = Vec::new();
        self.sample_into(dt, &mut out)?;
        Ok(out)
    }

    /// [`Self::sample`] into a reused buffer (cleared first).
    pub fn sample_into(
        &self,
        dt: f64,
        out: &mut Vec<(f64, [f64; 3])>,
    ) -> Result<(), TrajectoryError> {
        out.clear();
        let bad = TrajectoryError::InvalidSampleInterval {
            dt,
            max: MAX_SAMPLES,
        };
        if !(dt.is_finite() && dt > 0.0) {
            return Err(bad);
        }
        let steps = (self.duration / dt + 1e-9).floor();
        if steps.is_nan() || steps >= MAX_SAMPLES as f64 {
            return Err(bad);
        }
        let steps = steps as usize;
        out.reserve(steps + 1);
        let mut seg = 0;
        let last = self.durations.len() - 1;
        for i in 0..=steps {
            let t = (i as f64 * dt).min(self.duration);
            // Times increase, so walk the segments instead of searching.
            while seg < last && t >= self.starts[seg + 1] {
                seg += 1;
            }
            let tau = if t >= self.duration {
                1.0
            } else {
                ((t - self.starts[seg]) / self.durations[seg]).clamp(0.0, 1.0)
            };
            out.push((t, self.eval_segment(seg, 0, tau)));
        }
        Ok(())
    }

    /// The minimised cost: sum over segments and axes of the integral over time of the squared
    /// derivative of order [`Self::cost_derivative`].
    pub fn cost(&self) -> f64 {
        // Gauss-Legendre is exact for this degree and, unlike the quadratic form in the
        // monomial coefficients, does not cancel away ~8 digits at degree 11.
        let rule = gauss_legendre(self.coeffs - self.derivative);
        let mut total = 0.0;
        for (seg, &duration) in self.durations.iter().enumerate() {
            let unit: f64 = rule
                .iter()
                .map(|&(tau, w)| {
                    let d = self.eval_segment(seg, self.derivative, tau);
                    w * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                })
                .sum();
            total += unit * duration;
        }
        total
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    // Tolerances are set by the monomial basis on [0, 1]: at tau = 1 a degree-11 segment
    // amplifies rounding by ~3.5e4 in position and by ~1e7 in the 4th derivative. Over 3,000
    // random 2-7 waypoint paths the worst cases were 1.5e-11, 8e-9 and 2e-8; a real bug
    // shows up as O(1).
    const MISS: f64 = 1e-10;
    const JUMP: f64 = 1e-7;
    const REST: f64 = 1e-7;

    const SNAP: TrajectoryOptions = TrajectoryOptions {
        derivative: 4,
        ..TrajectoryOptions::PAPER
    };

    const ZIGZAG: [[f64; 3]; 5] = [
        [0.0, 0.0, 10.0],
        [8.0, 3.0, 12.0],
        [5.0, 12.0, 15.0],
        [-4.0, 9.0, 11.0],
        [-6.0, -2.0, 14.0],
    ];

    fn max_abs(v: &[f64; 3]) -> f64 {
        v.iter().fold(0.0, |m, x| m.max(x.abs()))
    }

    fn max_diff(a: &[f64; 3], b: &[f64; 3]) -> f64 {
        (0..3).fold(0.0, |m, i| m.max((a[i] - b[i]).abs()))
    }

    /// Left/right mismatch of derivatives `0..=max_order` (capped at `K - 1`) at the interior
    /// waypoints, relative to the largest magnitude of that order at those waypoints.
    fn worst_discontinuity(traj: &Trajectory, max_order: usize) -> f64 {
        let mut worst: f64 = 0.0;
        for order in 0..=max_order.min(traj.coeffs / 2 - 1) {
            let mut scale: f64 = 1e-300;
            let mut jump: f64 = 0.0;
            for seg in 0..traj.segment_count() - 1 {
                let left = traj.eval_segment(seg, order, 1.0);
                let right = traj.eval_segment(seg + 1, order, 0.0);
                scale = scale.max(max_abs(&left)).max(max_abs(&right));
                jump = jump.max(max_diff(&left, &right));
            }
            worst = worst.max(jump / scale);
        }
        worst
    }

    fn all_orders(traj: &Trajectory) -> f64 {
        worst_discontinuity(traj, usize::MAX)
    }

    /// Largest waypoint miss at either end of every segment, relative to the coordinates.
    fn worst_waypoint_miss(traj: &Trajectory, waypoints: &[[f64; 3]]) -> f64 {
        let size = waypoints.iter().fold(1.0_f64, |m, w| m.max(max_abs(w)));
        let mut worst: f64 = 0.0;
        for (seg, pair) in waypoints.windows(2).enumerate() {
            worst = worst.max(max_diff(&traj.eval_segment(seg, 0, 0.0), &pair[0]));
            worst = worst.max(max_diff(&traj.eval_segment(seg, 0, 1.0), &pair[1]));
        }
        worst / size
    }

    /// Largest end derivative of order `1..=min(4, K - 1)`, made dimensionless with the end
    /// segment's duration and the path size.
    fn worst_end_motion(traj: &Trajectory, size: f64) -> f64 {
        let last = traj.segment_count() - 1;
        let mut worst: f64 = 0.0;
        // Literal 4, not FIXED_END_DERIVATIVES: the requirement, not the implementation.
        for order in 1..=4.min(traj.coeffs / 2 - 1) {
            for (seg, tau) in [(0, 0.0), (last, 1.0)] {
                let d = traj.eval_segment(seg, order, tau);
                let unit = traj.durations[seg].powi(order as i32) / size;
                worst = worst.max(max_abs(&d) * unit);
            }
        }
        worst
    }

    #[test]
    fn straight_move_is_symmetric_monotone_and_at_rest() {
        for opts in [TrajectoryOptions::PAPER, SNAP] {
            let (a, b) = ([0.0, 0.0, 5.0], [10.0, 0.0, 5.0]);
            let traj = Trajectory::through(&[a, b], &opts).unwrap();
            let total = traj.duration();
            assert!((total - 4.793677685178481).abs() < 1e-12);
            assert_eq!(traj.position(0.0), a);
            assert!(max_diff(&traj.position(total), &b) < 10.0 * MISS);
            assert!((traj.position(0.5 * total)[0] - 5.0).abs() < 10.0 * MISS);
            let mut previous = f64::NEG_INFINITY;
            for i in 0..=1000 {
                let t = total * i as f64 / 1000.0;
                let p = traj.position(t);
                let mirror = traj.position(total - t);
                assert!(
                    (p[0] + mirror[0] - 10.0).abs() < 10.0 * MISS,
                    "asymmetric at {t}"
                );
                assert!(p[0] >= previous, "position not monotone at {t}");
                assert!(traj.velocity(t)[0] > -1e-9, "moves backwards at {t}");
                assert_eq!((p[1], p[2]), (0.0, 5.0));
                previous = p[0];
            }
            assert!(worst_end_motion(&traj, 10.0) < REST);
            // It does move: the peak speed of a rest-to-rest move exceeds the mean speed.
            assert!(traj.velocity(0.5 * total)[0] > 10.0 / total);
        }
    }

    #[test]
    fn symmetric_waypoints_give_mirrored_trajectory() {
        // Reversing the list and mirroring x -> 12 - x gives the same list back.
        let w = [
            [0.0, 0.0, 10.0],
            [3.0, 4.0, 12.0],
            [9.0, 4.0, 12.0],
            [12.0, 0.0, 10.0],
        ];
        for opts in [TrajectoryOptions::PAPER, SNAP] {
            let traj = Trajectory::through(&w, &opts).unwrap();
            let total = traj.duration();
            for i in 0..=500 {
                let t = total * i as f64 / 500.0;
                let p = traj.position(t);
                let q = traj.position(total - t);
                let mirrored = [12.0 - q[0], q[1], q[2]];
                assert!(max_diff(&p, &mirrored) < 1e-9, "asymmetric at {t}: {p:?}");
            }
        }
    }

    #[test]
    fn interior_derivatives_are_continuous() {
        for opts in [
            TrajectoryOptions::PAPER,
            SNAP,
            TrajectoryOptions {
                coeffs: 8,
                ..TrajectoryOptions::PAPER
            },
        ] {
            let traj = Trajectory::through(&ZIGZAG, &opts).unwrap();
            assert!(all_orders(&traj) < JUMP, "{opts:?}");
            // Order K is not constrained and really does jump, so the check can fail.
            let k = opts.coeffs / 2;
            let left = traj.eval_segment(0, k, 1.0);
            let right = traj.eval_segment(1, k, 0.0);
            assert!(max_diff(&left, &right) > 1e-3 * max_abs(&left));
        }
    }

    #[test]
    fn starts_and_ends_at_rest() {
        for opts in [TrajectoryOptions::PAPER, SNAP] {
            let traj = Trajectory::through(&ZIGZAG, &opts).unwrap();
            assert!(worst_end_motion(&traj, 15.0) < REST, "{opts:?}");
            // Derivative 5 is free at the ends (K = 6) and generally non-zero.
            assert!(max_abs(&traj.derivative(5, 0.0)) > 1e-3);
        }
    }

    #[test]
    fn waypoints_are_hit() {
        let traj = Trajectory::through(&ZIGZAG, &TrajectoryOptions::PAPER).unwrap();
        assert_eq!(traj.segment_count(), 4);
        let mut t = 0.0;
        for (i, w) in ZIGZAG.iter().enumerate().take(4) {
            // Segment starts store the waypoint as c_0, so the hit there is exact.
            assert_eq!(&traj.position(t), w);
            t += traj.segment_durations()[i];
        }
        assert!(max_diff(&traj.position(traj.duration()), &ZIGZAG[4]) < 15.0 * MISS);
        assert!(worst_waypoint_miss(&traj, &ZIGZAG) < MISS);
        assert_eq!(traj.position(-3.0), ZIGZAG[0]);
        assert_eq!(traj.position(1e9), traj.position(traj.duration()));
        assert!(traj.position(f64::NAN)[0].is_nan());
    }

    /// Perturbs the solved free unknowns by `+delta` and `-delta` and rebuilds.
    fn perturbed_costs(
        solver: &TrajectorySolver,
        waypoints: &[[f64; 3]],
        times: &[f64],
        delta: &[f64],
    ) -> (f64, f64) {
        let plus: Vec<f64> = solver.free.iter().zip(delta).map(|(x, d)| x + d).collect();
        let minus: Vec<f64> = solver.free.iter().zip(delta).map(|(x, d)| x - d).collect();
        let cost = |free: &[f64]| solver.build(waypoints, times, free).unwrap().cost();
        (cost(&plus), cost(&minus))
    }

    /// The solve uses the exact unit-cost matrix; `cost()` integrates the stored polynomials
    /// by quadrature, so the two sides of this check are computed independently. `cost()` is
    /// good to ~1e-10 relative (snap evaluated near tau = 1), hence the slack.
    fn check_optimal(opts: &TrajectoryOptions, waypoints: &[[f64; 3]], times: &[f64]) {
        let mut solver = TrajectorySolver::new(opts).unwrap();
        let best = solver.with_times(waypoints, times).unwrap();
        let optimum = best.cost();
        assert!(optimum > 0.0);
        assert!(!solver.free.is_empty());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for trial in 0..300 {
            let size = [1e-3, 1e-1, 10.0][trial % 3];
            let delta: Vec<f64> = solver
                .free
                .iter()
                .map(|_| size * rng.random_range(-1.0..1.0))
                .collect();
            let (plus, minus) = perturbed_costs(&solver, waypoints, times, &delta);
            assert!(plus >= optimum * (1.0 - 1e-9), "{plus} < {optimum}");
            assert!(minus >= optimum * (1.0 - 1e-9), "{minus} < {optimum}");
            // At the minimum the change is purely quadratic, so +delta and -delta cost the
            // same; a wrong solution has a linear term that breaks this.
            let rise = 0.5 * (plus + minus) - optimum;
            assert!(
                (plus - minus).abs() <= 1e-6 * rise + 1e-9 * optimum,
                "linear term: {plus} vs {minus} (rise {rise})"
            );
        }
    }

    #[test]
    fn optimum_beats_every_perturbation() {
        for opts in [TrajectoryOptions::PAPER, SNAP] {
            let times = segment_times(&ZIGZAG, &opts).unwrap();
            check_optimal(&opts, &ZIGZAG, &times);
            check_optimal(&opts, &ZIGZAG, &[0.5, 20.0, 3.0, 0.2]);
            check_optimal(&opts, &ZIGZAG[..2], &[3.0]);
        }
    }

    #[test]
    fn acceleration_and_snap_each_minimise_their_own_cost() {
        let accel = Trajectory::through(&ZIGZAG, &TrajectoryOptions::PAPER).unwrap();
        let snap = Trajectory::through(&ZIGZAG, &SNAP).unwrap();
        assert_eq!(accel.segment_durations(), snap.segment_durations());
        let recost = |t: &Trajectory, r: usize| {
            Trajectory::from_parts(
                12,
                r,
                t.segment_durations().to_vec(),
                t.coefficients().to_vec(),
            )
            .unwrap()
            .cost()
        };
        assert!(accel.cost() < recost(&snap, 2) * (1.0 - 1e-6));
        assert!(snap.cost() < recost(&accel, 4) * (1.0 - 1e-6));
        for traj in [&accel, &snap] {
            assert!(worst_waypoint_miss(traj, &ZIGZAG) < MISS);
            assert!(all_orders(traj) < JUMP);
            assert!(worst_end_motion(traj, 15.0) < REST);
        }
    }

    #[test]
    fn segment_time_matches_hand_computed_values() {
        // t = (2d/v)(1 + 6.5 (v/a) exp(-2d/v)), e.g. d = 10: 4 (1 + 10.8333 e^-4) = 4.79368.
        let cases = [
            (10.0, 5.0, 3.0, 4.793677685178481),
            (1.0, 5.0, 3.0, 3.3047201994877713),
            (30.0, 5.0, 3.0, 12.00079874760593),
            (4.0, 2.0, 1.0, 4.952413222214178),
            (0.0, 5.0, 3.0, 0.01),
            (0.001, 5.0, 3.0, 0.01),
        ];
        for (d, v, a, expected) in cases {
            let t = segment_time(d, v, a);
            assert!((t - expected).abs() < 1e-12, "d = {d}: {t} vs {expected}");
        }
        assert!(segment_time(f64::NAN, 5.0, 3.0).is_nan());
        assert!(segment_time(1.0, 0.0, 3.0).is_nan());
        assert!(segment_time(-1.0, 5.0, 3.0).is_nan());
        let times = segment_times(&[[0.0; 3], [6.0, 8.0, 0.0], [6.0, 8.0, 0.0]], &SNAP).unwrap();
        assert_eq!(times, vec![segment_time(10.0, 5.0, 3.0), 0.01]);
    }

    #[test]
    fn long_and_short_segments_stay_accurate() {
        let base = [1.0, 2.0, 1.5, 0.7];
        for opts in [TrajectoryOptions::PAPER, SNAP] {
            let reference = Trajectory::with_times(&ZIGZAG, &base, &opts).unwrap();
            // Scaling every segment time by alpha gives p(t / alpha) exactly (the minimiser
            // is time-scale invariant); raw-time ill-conditioning would break this at 60 s.
            for alpha in [60.0, 0.01] {
                let times: Vec<f64> = base.iter().map(|t| t * alpha).collect();
                let traj = Trajectory::with_times(&ZIGZAG, &times, &opts).unwrap();
                assert!(worst_waypoint_miss(&traj, &ZIGZAG) < MISS);
                assert!(all_orders(&traj) < JUMP);
                assert!(worst_end_motion(&traj, 15.0) < REST);
                for order in 0..=5 {
                    let times = (0..=200).map(|i| reference.duration() * i as f64 / 200.0);
                    let (mut scale, mut error) = (0.0_f64, 0.0_f64);
                    for t in times {
                        let want = reference.derivative(order, t);
                        let got = traj.derivative(order, t * alpha);
                        let got = got.map(|x| x * alpha.powi(order as i32));
                        scale = scale.max(max_abs(&want));
                        error = error.max(max_diff(&want, &got));
                    }
                    assert!(
                        error < 1e-8 * scale,
                        "alpha {alpha}, order {order}: {error}"
                    );
                }
            }
            // Long and short segments mixed in one trajectory (40x ratios). Next to a short
            // segment a long one carries (T_long / T_short)^j larger normalised derivatives,
            // which the monomial basis pays for in digits at tau = 1.
            let traj = Trajectory::with_times(&ZIGZAG, &[0.5, 20.0, 60.0, 1.5], &opts).unwrap();
            assert!(worst_waypoint_miss(&traj, &ZIGZAG) < 1e-7);
            assert!(worst_discontinuity(&traj, 3) < 1e-6);
            assert!(all_orders(&traj) < 1e-5);
            assert!(worst_end_motion(&traj, 15.0) < REST);
        }
    }

    #[test]
    fn far_from_the_origin_is_a_translated_copy() {
        let offset = [1e5, -2e5, 3e3];
        let moved: Vec<[f64; 3]> = ZIGZAG
            .iter()
            .map(|w| [w[0] + offset[0], w[1] + offset[1], w[2] + offset[2]])
            .collect();
        let here = Trajectory::through(&ZIGZAG, &TrajectoryOptions::PAPER).unwrap();
        let there = Trajectory::through(&moved, &TrajectoryOptions::PAPER).unwrap();
        for i in 0..=100 {
            let t = here.duration() * i as f64 / 100.0;
            let a = here.position(t);
            let b = there.position(t);
            let b = [b[0] - offset[0], b[1] - offset[1], b[2] - offset[2]];
            assert!(max_diff(&a, &b) < 1e-9);
        }
        assert!((here.cost() - there.cost()).abs() < 1e-9 * here.cost());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let paper = TrajectoryOptions::PAPER;
        let two = [[0.0; 3], [1.0, 0.0, 0.0]];
        let nan = [[0.0; 3], [f64::NAN, 0.0, 0.0]];
        assert_eq!(
            Trajectory::through(&nan, &paper),
            Err(TrajectoryError::NonFiniteWaypoint { index: 1 })
        );
        let inf = [[0.0; 3], [1.0, 0.0, 0.0], [0.0, f64::INFINITY, 0.0]];
        assert_eq!(
            Trajectory::with_times(&inf, &[1.0, 1.0], &paper),
            Err(TrajectoryError::NonFiniteWaypoint { index: 2 })
        );
        assert_eq!(
            Trajectory::through(&two[..1], &paper),
            Err(TrajectoryError::TooFewWaypoints { got: 1 })
        );
        assert_eq!(
            Trajectory::through(&[], &paper),
            Err(TrajectoryError::TooFewWaypoints { got: 0 })
        );
        for coeffs in [11, 3, 0, MAX_COEFFS + 2] {
            let opts = TrajectoryOptions { coeffs, ..paper };
            let err = Trajectory::through(&two, &opts).unwrap_err();
            assert!(
                matches!(err, TrajectoryError::InvalidCoeffs { .. }),
                "{coeffs}"
            );
            assert!(TrajectorySolver::new(&opts).is_err());
        }
        // Snap needs at least 8 coefficients.
        let opts = TrajectoryOptions { coeffs: 6, ..SNAP };
        assert!(matches!(
            Trajectory::through(&two, &opts),
            Err(TrajectoryError::InvalidCoeffs { min: 8, .. })
        ));
        for derivative in [0, MAX_DERIVATIVE + 1] {
            let opts = TrajectoryOptions {
                derivative,
                coeffs: MAX_COEFFS,
                ..paper
            };
            assert!(matches!(
                Trajectory::through(&two, &opts),
                Err(TrajectoryError::InvalidDerivative { .. })
            ));
        }
        for t in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                Trajectory::with_times(&two, &[t], &paper),
                Err(TrajectoryError::InvalidSegmentTime { index: 0, .. })
            ));
        }
        assert_eq!(
            Trajectory::with_times(&two, &[1.0, 1.0], &paper),
            Err(TrajectoryError::SegmentTimeCount {
                expected: 1,
                got: 2
            })
        );
        for v in [0.0, -5.0, f64::NAN, f64::INFINITY] {
            let opts = TrajectoryOptions {
                max_speed_mps: v,
                ..paper
            };
            assert!(matches!(
                Trajectory::through(&two, &opts),
                Err(TrajectoryError::InvalidLimit { .. })
            ));
            // Explicit times do not need the limits.
            assert!(Trajectory::with_times(&two, &[1.0], &opts).is_ok());
        }
        // Finite but overflowing inputs are reported, not returned as NaN trajectories.
        let huge = [[0.0; 3], [1e307, 0.0, 0.0], [-1e307, 0.0, 0.0]];
        assert!(Trajectory::with_times(&huge, &[1.0, 1.0], &paper).is_err());
        assert!(Trajectory::with_times(&two, &[1e-300], &paper).is_err());
        let traj = Trajectory::through(&two, &paper).unwrap();
        for dt in [0.0, -0.1, f64::NAN, f64::INFINITY, 1e-300] {
            assert!(matches!(
                traj.sample(dt),
                Err(TrajectoryError::InvalidSampleInterval { .. })
            ));
        }
        assert!(Trajectory::from_parts(12, 2, vec![1.0], vec![0.0; 35]).is_err());
        assert!(Trajectory::from_parts(12, 2, vec![], vec![]).is_err());
        assert!(Trajectory::from_parts(12, 2, vec![-1.0], vec![0.0; 36]).is_err());
        let mut c = vec![0.0; 36];
        c[3] = f64::NAN;
        assert_eq!(
            Trajectory::from_parts(12, 2, vec![1.0], c),
            Err(TrajectoryError::NonFiniteCoefficient)
        );
    }

    #[test]
    fn coincident_waypoints_get_a_minimal_segment() {
        let w = [[0.0; 3], [4.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 3.0, 0.0]];
        for opts in [TrajectoryOptions::PAPER, SNAP] {
            let traj = Trajectory::through(&w, &opts).unwrap();
            assert_eq!(traj.segment_durations()[1], MIN_SEGMENT_TIME_S);
            assert!(worst_waypoint_miss(&traj, &w) < MISS);
            // A 0.01 s segment between ~5 s ones costs digits in its highest derivatives (its
            // tau = 1 value is divided by T^j); up to jerk they still match to ~1e-8.
            assert!(worst_discontinuity(&traj, 3) < 1e-7);
            assert!(all_orders(&traj) < 1e-2);
            assert!(worst_end_motion(&traj, 5.0) < REST);
        }
    }

    #[test]
    fn sampling_hits_multiples_of_dt_and_the_end_when_it_lands() {
        let w = [[0.0; 3], [3.0, 1.0, 0.0], [5.0, 5.0, 2.0]];
        let traj = Trajectory::with_times(&w, &[1.0, 1.5], &TrajectoryOptions::PAPER).unwrap();
        let samples = traj.sample(0.5).unwrap();
        let times: Vec<f64> = samples.iter().map(|s| s.0).collect();
        assert_eq!(times, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5]);
        for (t, p) in &samples {
            assert_eq!(p, &traj.position(*t));
        }
        assert_eq!(samples[2].1, w[1]);
        // 25 * 0.1 rounds above 2.5; the end is still included, at exactly 2.5.
        let samples = traj.sample(0.1).unwrap();
        assert_eq!(samples.len(), 26);
        assert_eq!(samples[25].0, 2.5);
        let samples = traj.sample(0.3).unwrap();
        assert_eq!(samples.len(), 9);
        assert!((samples[8].0 - 2.4).abs() < 1e-12);
        // 0.3 / 0.1 rounds to 2.9999999999999996: the end must still be included.
        let short = Trajectory::with_times(&w[..2], &[0.3], &TrajectoryOptions::PAPER).unwrap();
        let samples = short.sample(0.1).unwrap();
        assert_eq!(samples.len(), 4);
        assert_eq!(samples[3].0, 0.3);
        let mut buf = vec![(9.0, [9.0; 3])];
        traj.sample_into(10.0, &mut buf).unwrap();
        assert_eq!(buf, vec![(0.0, w[0])]);
    }

    #[test]
    fn seconds_coefficients_and_round_trip_agree() {
        let traj = Trajectory::through(&ZIGZAG, &TrajectoryOptions::PAPER).unwrap();
        let copy = Trajectory::from_parts(
            traj.coeffs_per_axis(),
            traj.cost_derivative(),
            traj.segment_durations().to_vec(),
            traj.coefficients().to_vec(),
        )
        .unwrap();
        assert_eq!(copy, traj);
        let seconds = traj.coefficients_seconds();
        let n = traj.coeffs_per_axis();
        let mut start = 0.0;
        for (seg, &d) in traj.segment_durations().iter().enumerate() {
            let local = 0.37 * d;
            let p = traj.position(start + local);
            for (axis, want) in p.iter().enumerate() {
                let c = &seconds[(seg * 3 + axis) * n..(seg * 3 + axis + 1) * n];
                let got = c.iter().rev().fold(0.0, |acc, c| acc * local + c);
                assert!((got - want).abs() < 1e-9);
            }
            start += d;
        }
    }

    #[test]
    fn hermite_basis_reproduces_end_derivatives() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for coeffs in (2..=MAX_COEFFS).step_by(2) {
            let basis = Basis::new(coeffs, 1).unwrap();
            let k = coeffs / 2;
            for _ in 0..10 {
                let d: Vec<f64> = (0..coeffs).map(|_| rng.random_range(-1.0..1.0)).collect();
                let rows = basis.hermite.chunks_exact(coeffs);
                let c: Vec<f64> = rows
                    .clone()
                    .map(|row| row.iter().zip(&d).map(|(h, x)| h * x).sum())
                    .collect();
                let size: Vec<f64> = rows
                    .map(|row| row.iter().zip(&d).map(|(h, x)| (h * x).abs()).sum())
                    .collect();
                for j in 0..k {
                    let at0 = falling(j, j) * c[j];
                    let at1: f64 = (j..coeffs).map(|i| falling(i, j) * c[i]).sum();
                    assert!((at0 - d[j]).abs() < 1e-15);
                    // Only rounding of the exact matrix: bounded by the summed magnitudes.
                    let bound: f64 = (j..coeffs).map(|i| falling(i, j) * size[i]).sum();
                    let err = (at1 - d[k + j]).abs();
                    assert!(
                        err < 8.0 * f64::EPSILON * bound,
                        "coeffs {coeffs}, order {j}"
                    );
                }
            }
        }
    }

    #[test]
    fn gauss_legendre_is_exact_to_degree_2m_minus_1() {
        for m in 1..=MAX_COEFFS {
            let rule = gauss_legendre(m);
            assert_eq!(rule.len(), m);
            for degree in 0..2 * m {
                let got: f64 = rule.iter().map(|(x, w)| w * x.powi(degree as i32)).sum();
                let want = 1.0 / (degree + 1) as f64;
                assert!((got - want).abs() < 1e-14, "m {m}, degree {degree}");
            }
        }
    }

    #[test]
    fn every_supported_shape_is_well_posed() {
        for coeffs in (2..=MAX_COEFFS).step_by(2) {
            for derivative in 1..=MAX_DERIVATIVE.min(coeffs / 2) {
                let opts = TrajectoryOptions {
                    coeffs,
                    derivative,
                    ..TrajectoryOptions::PAPER
                };
                for n in [2, 3, 5] {
                    let traj = Trajectory::through(&ZIGZAG[..n], &opts)
                        .unwrap_or_else(|e| panic!("{opts:?}, {n} waypoints: {e}"));
                    let miss = worst_waypoint_miss(&traj, &ZIGZAG[..n]);
                    assert!(miss < 1e-9, "{opts:?}: miss {miss}");
                    let jump = all_orders(&traj);
                    assert!(jump < 1e-7, "{opts:?}: jump {jump}");
                    let rest = worst_end_motion(&traj, 15.0);
                    assert!(rest < 1e-6, "{opts:?}: rest {rest}");
                }
            }
        }
    }

    #[test]
    fn solver_reuse_matches_fresh_builds() {
        let mut solver = TrajectorySolver::new(&TrajectoryOptions::PAPER).unwrap();
        for n in [5, 3, 5, 2] {
            let reused = solver.through(&ZIGZAG[..n]).unwrap();
            let fresh = Trajectory::through(&ZIGZAG[..n], &TrajectoryOptions::PAPER).unwrap();
            assert_eq!(reused, fresh);
        }
        // An error leaves the solver usable.
        assert!(solver.with_times(&ZIGZAG, &[1.0]).is_err());
        assert!(solver.through(&ZIGZAG).is_ok());
    }

    #[test]
    fn time_scaling_slows_the_same_path() {
        let traj = Trajectory::through(&ZIGZAG, &TrajectoryOptions::PAPER).unwrap();
        for k in [1.0, 1.5, 2.0, 3.7] {
            let slow = traj.time_scaled(k);
            assert!((slow.duration() - k * traj.duration()).abs() < 1e-9 * traj.duration());
            for (a, b) in slow
                .segment_durations()
                .iter()
                .zip(traj.segment_durations())
            {
                assert!((a - k * b).abs() < 1e-12 * b);
            }
            for i in 0..=50 {
                let t = traj.duration() * i as f64 / 50.0;
                let p = max_diff(&slow.position(k * t), &traj.position(t));
                assert!(p < 1e-9, "k = {k}, t = {t}: position off by {p}");
                let v = traj.velocity(t).map(|x| x / k);
                assert!(
                    max_diff(&slow.velocity(k * t), &v) < 1e-9,
                    "k = {k}, t = {t}"
                );
                let a = traj.acceleration(t).map(|x| x / (k * k));
                assert!(
                    max_diff(&slow.acceleration(k * t), &a) < 1e-9,
                    "k = {k}, t = {t}"
                );
            }
        }
        // The original moves: a scaling that did nothing to velocities would fail above.
        assert!(max_abs(&traj.velocity(0.5 * traj.duration())) > 0.1);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e308] {
            assert_eq!(traj.time_scaled(bad), traj, "factor {bad}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn random_paths_are_continuous_and_hit_waypoints(
            points in prop::collection::vec(prop::array::uniform3(-50.0..50.0f64), 2..8),
            snap in any::<bool>(),
        ) {
            let opts = if snap { SNAP } else { TrajectoryOptions::PAPER };
            let traj = Trajectory::through(&points, &opts).unwrap();
            prop_assert!(worst_waypoint_miss(&traj, &points) < MISS);
            prop_assert!(worst_discontinuity(&traj, 2) < 1e-9);
            prop_assert!(all_orders(&traj) < JUMP);
            prop_assert!(worst_end_motion(&traj, 50.0) < REST);
            prop_assert!(traj.cost().is_finite());
        }
    }
}
