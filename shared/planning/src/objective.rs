//! The informative objective of a candidate plan (Eqs. ipp_problem and info_objective).
//!
//! A plan's value is the reduction of Tr(P) (optionally only over "interesting" cells, those whose
//! mean is >= mu_th) after predicting every measurement along it, divided by max(T, 1/f) ("rate"),
//! or multiplied by e^(-lambda T) ("exponential", RIG-tree's form).
//!
//! Exact and fast: the predicted covariance does not depend on measured values, and fusing a plan's
//! measurements one by one equals one batch update with all of them. Identical blocks seen more than
//! once carry the same row of H, so they merge exactly into one row whose information 1/r is the sum
//! of theirs. With the M unique rows H' and their noise R':
//!
//!   gain = tr_I(P H'^T S^-1 H' P) = tr(S^-1 C),  S = H' P H'^T + R',  C = H' Q H'^T,
//!
//! where Q = P D_I P (D_I selects the interesting cells) is computed once per replan. An evaluation
//! then costs about M^3 / 2 instead of n^2 per predicted measurement.
//!
//! Every candidate of one replan starts at the UAV's position and captures there at t = 0, so that
//! capture is common to all of them. [`Evaluator::with_start`] fuses it once into P (and Q) per
//! replan; an evaluation then only factorises the rows of its other captures. Sequential fusion
//! equals batch fusion, so this stays exact, and with M the rows of a typical plan shrinking by a
//! footprint the M^3 cost roughly halves.

use crate::trajectory::{Trajectory, TrajectoryError, TrajectoryOptions};
use faer::linalg::solvers::DenseSolveCore;
use faer::{Accum, MatMut, MatRef, Par, Side};
use terrain_mapping::FusionError;
use terrain_mapping::fusion::{Workspace, predict_covariance_in_place};
use terrain_mapping::{Block, Grid, SensorModel};

/// How a plan's information gain and its duration combine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ObjectiveKind {
    /// gain / max(T, 1/f).
    Rate,
    /// gain * e^(-lambda T).
    Exponential { lambda_per_s: f64 },
}

/// An axis-aligned box in (x, y, altitude), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Bounds {
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|k| p[k] >= self.min[k] && p[k] <= self.max[k])
    }

    pub fn clamp(&self, p: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|k| p[k].clamp(self.min[k], self.max[k]))
    }

    /// Tolerance of the feasibility check, metres: a polynomial that touches a bound at a waypoint
    /// may step a rounding error past it.
    pub const SLACK_M: f64 = 1e-9;

    fn contains_with_slack(&self, p: [f64; 3]) -> bool {
        (0..3).all(|k| p[k] >= self.min[k] - Self::SLACK_M && p[k] <= self.max[k] + Self::SLACK_M)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ObjectiveOptions {
    pub kind: ObjectiveKind,
    /// mu_th: count only cells whose mean is >= this. None: the whole trace.
    pub threshold: Option<f64>,
    /// Plans with more measurements are rejected (the paper's limit of 10).
    pub max_measurements: usize,
    pub camera_rate_hz: f64,
    pub bounds: Bounds,
    /// Spacing of the samples that check a plan stays inside `bounds`, seconds.
    pub bounds_check_dt_s: f64,
    /// Arithmetic of the fast gain (the naive reference is always f64).
    pub precision: Precision,
}

/// Arithmetic of the fast gain; see [`GainScalar`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F64,
    F32,
}

/// Why a plan was rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    TooManyMeasurements(usize),
    /// Time and position of the first sample outside the bounds.
    OutOfBounds {
        t_s: f64,
        position: [f64; 3],
    },
    Trajectory(TrajectoryError),
}

/// The value of one candidate plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    /// The objective to maximise; -inf when rejected.
    pub value: f64,
    pub gain: f64,
    pub duration_s: f64,
    pub measurements: usize,
    pub rejection: Option<Rejection>,
}

impl Evaluation {
    fn rejected(r: Rejection, duration_s: f64, measurements: usize) -> Self {
        Self {
            value: f64::NEG_INFINITY,
            gain: 0.0,
            duration_s,
            measurements,
            rejection: Some(r),
        }
    }

    pub fn feasible(&self) -> bool {
        self.rejection.is_none()
    }
}

/// How C = H' Q H'^T is obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GainMethod {
    /// Precompute Q = P D_I P (n x n) once; evaluations gather from it. Best for many evaluations
    /// on maps up to a few thousand cells.
    Gram,
    /// C = F^T F with F = rows I of P H'^T, per evaluation; no n x n precomputation.
    Direct,
}

/// A read-only view of a map snapshot: geometry, mean and covariance (n x n, symmetric).
#[derive(Debug, Clone, Copy)]
pub struct MapView<'a> {
    pub grid: Grid,
    pub mean: &'a [f64],
    pub cov: &'a [f64],
}

/// Everything one replan needs to score candidates, built once from a map snapshot. Shared by
/// reference across worker threads; each evaluation is single-threaded.
pub struct Evaluator<'a> {
    pub grid: Grid,
    pub sensor: &'a SensorModel,
    /// n x n symmetric covariance of the snapshot.
    pub cov: &'a [f64],
    pub options: ObjectiveOptions,
    pub trajectory: TrajectoryOptions,
    /// Indices of the cells the gain counts.
    interesting: Vec<usize>,
    /// The snapshot prepared for the gain (not built by [`Evaluator::with_start`], whose
    /// evaluations that do not begin at the start use the direct f64 gain on `cov`).
    prepared: Option<Prepared>,
    start: Option<Conditioned>,
}

/// The snapshot with the capture at the replan's start already fused in.
struct Conditioned {
    site: [f64; 3],
    /// tr_I reduction of that capture alone.
    gain0: f64,
    prepared: Prepared,
}

/// One covariance P made ready for the fast gain, by method and precision.
enum Prepared {
    /// P and Q = P D_I P interleaved entry by entry, so one gather reads both.
    Gram64(Vec<[f64; 2]>),
    Gram32(Vec<[f32; 2]>),
    Direct64(Vec<f64>),
    Direct32(Vec<f32>),
}

impl Prepared {
    fn new(
        cov: Vec<f64>,
        n: usize,
        interesting: &[usize],
        method: GainMethod,
        precision: Precision,
        par: Par,
    ) -> Self {
        match (method, precision) {
            (GainMethod::Gram, precision) => {
                let q = gram(&cov, n, interesting, par);
                match precision {
                    Precision::F64 => {
                        Self::Gram64(cov.into_iter().zip(q).map(|(p, q)| [p, q]).collect())
                    }
                    Precision::F32 => Self::Gram32(
                        cov.into_iter()
                            .zip(q)
                            .map(|(p, q)| [p as f32, q as f32])
                            .collect(),
                    ),
                }
            }
            (GainMethod::Direct, Precision::F64) => Self::Direct64(cov),
            (GainMethod::Direct, Precision::F32) => {
                Self::Direct32(cov.into_iter().map(|v| v as f32).collect())
            }
        }
    }

    fn gain(&self, grid: &Grid, interesting: &[usize], obs: &[(Block, f64)]) -> f64 {
        match self {
            Self::Gram64(pq) => batch_gain_gram(grid, pq, interesting, obs),
            Self::Gram32(pq) => batch_gain_gram(grid, pq, interesting, obs),
            Self::Direct64(p) => batch_gain(grid, p, interesting, obs),
            Self::Direct32(p) => batch_gain(grid, p, interesting, obs),
        }
    }
}

impl<'a> Evaluator<'a> {
    /// Prepares a replan on a snapshot (mean and covariance). The threshold set is taken from this
    /// mean, as the authors' objective does.
    pub fn new(
        map: MapView<'a>,
        sensor: &'a SensorModel,
        options: ObjectiveOptions,
        trajectory: TrajectoryOptions,
        method: GainMethod,
        par: Par,
    ) -> Self {
        let mut ev = Self::bare(map, sensor, options, trajectory);
        // Direct in f64 reads the snapshot itself.
        if !(method == GainMethod::Direct && ev.options.precision == Precision::F64) {
            ev.prepared = Some(Prepared::new(
                ev.cov.to_vec(),
                ev.grid.cells(),
                &ev.interesting,
                method,
                ev.options.precision,
                par,
            ));
        }
        ev
    }

    /// As [`Evaluator::new`], for plans that all start (and so capture first) at `start`: that
    /// capture is fused once here, so each evaluation only pays for the plan's other captures.
    pub fn with_start(
        map: MapView<'a>,
        sensor: &'a SensorModel,
        options: ObjectiveOptions,
        trajectory: TrajectoryOptions,
        method: GainMethod,
        start: [f64; 3],
        par: Par,
    ) -> Result<Self, FusionError> {
        let mut ev = Self::bare(map, sensor, options, trajectory);
        let n = ev.grid.cells();
        let mut p1 = ev.cov.to_vec();
        let obs = ev.observations(start);
        predict_covariance_in_place(&ev.grid, &mut p1, &obs, &mut Workspace::default(), par)?;
        let gain0 = ev
            .interesting
            .iter()
            .map(|&i| ev.cov[i * n + i] - p1[i * n + i])
            .sum();
        let prepared = Prepared::new(p1, n, &ev.interesting, method, ev.options.precision, par);
        ev.start = Some(Conditioned {
            site: start,
            gain0,
            prepared,
        });
        Ok(ev)
    }

    fn bare(
        map: MapView<'a>,
        sensor: &'a SensorModel,
        options: ObjectiveOptions,
        trajectory: TrajectoryOptions,
    ) -> Self {
        let MapView { grid, mean, cov } = map;
        let n = grid.cells();
        assert_eq!(cov.len(), n * n, "covariance is not n x n");
        assert_eq!(mean.len(), n, "mean has the wrong length");
        let interesting: Vec<usize> = match options.threshold {
            Some(th) => (0..n).filter(|&i| mean[i] >= th).collect(),
            None => (0..n).collect(),
        };
        Self {
            grid,
            sensor,
            cov,
            options,
            trajectory,
            interesting,
            prepared: None,
            start: None,
        }
    }

    /// Cells the gain counts.
    pub fn interesting_cells(&self) -> &[usize] {
        &self.interesting
    }

    /// Sum of the snapshot's variances over the counted cells.
    pub fn counted_trace(&self) -> f64 {
        let n = self.grid.cells();
        self.interesting.iter().map(|&i| self.cov[i * n + i]).sum()
    }

    /// The measurement sites of a trajectory: every 1/f from its t = 0.
    pub fn sites(&self, traj: &Trajectory) -> Result<Vec<(f64, [f64; 3])>, TrajectoryError> {
        traj.sample(1.0 / self.options.camera_rate_hz)
    }

    /// Blocks and noise of a capture at p.
    pub fn observations(&self, p: [f64; 3]) -> Vec<(Block, f64)> {
        let var = self.sensor.variance(p[2]);
        self.sensor
            .capture_blocks(&self.grid, p[0], p[1], p[2])
            .into_iter()
            .map(|b| (b, var))
            .collect()
    }

    /// The gain of capturing at every site, exactly, by merged batch.
    pub fn gain(&self, sites: &[[f64; 3]]) -> f64 {
        let observe = |sites: &[[f64; 3]]| -> Vec<(Block, f64)> {
            sites.iter().flat_map(|&p| self.observations(p)).collect()
        };
        match (&self.start, sites.split_first()) {
            // Within rounding of the start: a trajectory evaluated at t = 0.
            (Some(c), Some((first, rest)))
                if (0..3).all(|k| (first[k] - c.site[k]).abs() <= 1e-9) =>
            {
                c.gain0
                    + c.prepared
                        .gain(&self.grid, &self.interesting, &observe(rest))
            }
            _ => self.batch_gain(&observe(sites)),
        }
    }

    /// The same gain the slow way: copy P, fuse each site in turn, compare traces.
    pub fn gain_naive(&self, sites: &[[f64; 3]]) -> f64 {
        let n = self.grid.cells();
        let mut p = self.cov.to_vec();
        let mut ws = Workspace::default();
        for &s in sites {
            let obs = self.observations(s);
            if predict_covariance_in_place(&self.grid, &mut p, &obs, &mut ws, Par::Seq).is_err() {
                return f64::NAN;
            }
        }
        self.interesting
            .iter()
            .map(|&i| self.cov[i * n + i] - p[i * n + i])
            .sum()
    }

    /// tr_I reduction of one batch update of the snapshot with these observations (any order,
    /// duplicates fine).
    pub fn batch_gain(&self, obs: &[(Block, f64)]) -> f64 {
        match &self.prepared {
            Some(p) => p.gain(&self.grid, &self.interesting, obs),
            None => batch_gain(&self.grid, self.cov, &self.interesting, obs),
        }
    }

    /// Scores a plan through these waypoints (the first is the UAV's position).
    pub fn evaluate(&self, waypoints: &[[f64; 3]]) -> Evaluation {
        match Trajectory::through(waypoints, &self.trajectory) {
            Ok(t) => self.evaluate_trajectory(&t),
            Err(e) => Evaluation::rejected(Rejection::Trajectory(e), 0.0, 0),
        }
    }

    /// Scores a given trajectory.
    pub fn evaluate_trajectory(&self, traj: &Trajectory) -> Evaluation {
        let duration = traj.duration();
        let sites = match self.sites(traj) {
            Ok(s) => s,
            Err(e) => return Evaluation::rejected(Rejection::Trajectory(e), duration, 0),
        };
        if sites.len() > self.options.max_measurements {
            return Evaluation::rejected(
                Rejection::TooManyMeasurements(sites.len()),
                duration,
                sites.len(),
            );
        }
        if let Some(r) = self.bounds_violation(traj) {
            return Evaluation::rejected(r, duration, sites.len());
        }
        let points: Vec<[f64; 3]> = sites.iter().map(|s| s.1).collect();
        let gain = self.gain(&points);
        Evaluation {
            value: self.combine(gain, duration),
            gain,
            duration_s: duration,
            measurements: points.len(),
            rejection: None,
        }
    }

    /// Gain and duration into the objective.
    pub fn combine(&self, gain: f64, duration_s: f64) -> f64 {
        match self.options.kind {
            ObjectiveKind::Rate => gain / duration_s.max(1.0 / self.options.camera_rate_hz),
            ObjectiveKind::Exponential { lambda_per_s } => {
                gain * (-lambda_per_s * duration_s).exp()
            }
        }
    }

    /// The first sample (every `bounds_check_dt_s`, plus the end) outside the bounds.
    pub fn bounds_violation(&self, traj: &Trajectory) -> Option<Rejection> {
        let b = &self.options.bounds;
        let dt = self.options.bounds_check_dt_s;
        let steps = (traj.duration() / dt).ceil() as usize;
        (0..=steps).find_map(|k| {
            let t = (k as f64 * dt).min(traj.duration());
            let p = traj.position(t);
            (!b.contains_with_slack(p)).then_some(Rejection::OutOfBounds {
                t_s: t,
                position: p,
            })
        })
    }
}

/// The scalar type the gain is computed in. f64 is exact to rounding; f32 halves memory traffic
/// and runs the M x M factorisation about 2.4 times faster (measured at M = 1000), with a
/// relative error of the gain around 1e-6, far below what separates candidate plans.
pub trait GainScalar:
    faer::traits::RealField
    + Copy
    + std::ops::Add<Output = Self>
    + std::ops::AddAssign
    + std::ops::Mul<Output = Self>
    + std::ops::MulAssign
    + Send
    + Sync
{
    fn of(x: f64) -> Self;
    fn to_f64(self) -> f64;
}

impl GainScalar for f64 {
    fn of(x: f64) -> Self {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
}

impl GainScalar for f32 {
    fn of(x: f64) -> Self {
        x as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
}

/// Merges identical blocks (information adds): the unique rows of H' and their information.
fn merge_rows(obs: &[(Block, f64)]) -> Vec<(Block, f64)> {
    let mut items: Vec<(Block, f64)> = obs.iter().map(|&(b, r)| (b, 1.0 / r)).collect();
    items.sort_unstable_by_key(|a| a.0);
    let mut rows: Vec<(Block, f64)> = Vec::with_capacity(items.len());
    for (b, info) in items {
        match rows.last_mut() {
            Some(last) if last.0 == b => last.1 += info,
            _ => rows.push((b, info)),
        }
    }
    rows
}

/// The tr_I reduction of one batch update of `cov` with these observations (any order, duplicates
/// merged exactly), as ||L^-1 F^T||_F^2 with S = L L^T and F the interesting rows of P H'^T.
pub fn batch_gain<T: GainScalar>(
    grid: &Grid,
    cov: &[T],
    interesting: &[usize],
    obs: &[(Block, f64)],
) -> f64 {
    let n = grid.cells();
    let rows = merge_rows(obs);
    let m = rows.len();
    if m == 0 || interesting.is_empty() {
        return 0.0;
    }
    let h = BlockRows::new(grid, &rows);
    let mut s = vec![T::of(0.0); m * m];
    h.project_lower(n, cov, &mut s);
    let k = interesting.len();
    let mut f = vec![T::of(0.0); k * m];
    for (j, (cells, w)) in h.cells.iter().zip(&h.weights).enumerate() {
        let dst = &mut f[j * k..(j + 1) * k];
        for &b in cells {
            let col = &cov[b * n..(b + 1) * n];
            for (d, &i) in dst.iter_mut().zip(interesting) {
                *d += col[i];
            }
        }
        for d in dst.iter_mut() {
            *d *= *w;
        }
    }
    // tr(S^-1 F^T F) = ||L^-1 F^T||_F^2: one triangular solve with k right-hand sides (k m^2 / 2)
    // instead of forming F^T F (k m^2) and inverting S (m^3 / 3).
    let Some(llt) = factor_innovation(&mut s, &rows) else {
        return f64::NAN;
    };
    let mut ft = MatRef::from_column_major_slice(&f, k, m)
        .transpose()
        .to_owned();
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(llt.L(), ft.as_mut(), Par::Seq);
    let mut gain = 0.0;
    for r in 0..k {
        let col = ft.col(r).try_as_col_major().expect("contiguous column");
        let mut acc = T::of(0.0);
        for v in col.as_slice() {
            acc += *v * *v;
        }
        gain += acc.to_f64();
    }
    gain
}

/// As [`batch_gain`], with C = H' Q H'^T gathered from Q = P D_I P, stored interleaved with P.
pub fn batch_gain_gram<T: GainScalar>(
    grid: &Grid,
    pq: &[[T; 2]],
    interesting: &[usize],
    obs: &[(Block, f64)],
) -> f64 {
    let n = grid.cells();
    let rows = merge_rows(obs);
    let m = rows.len();
    if m == 0 || interesting.is_empty() {
        return 0.0;
    }
    let h = BlockRows::new(grid, &rows);
    let mut s = vec![T::of(0.0); m * m];
    let mut c = vec![T::of(0.0); m * m];
    h.project_lower_pair(n, pq, &mut s, &mut c);
    trace_of_solve(s, &c, &rows)
}

/// tr(S^-1 C) for S = (lower of) H' P H'^T plus the rows' noise, and C symmetric (its lower
/// triangle is read).
fn trace_of_solve<T: GainScalar>(mut s: Vec<T>, c: &[T], rows: &[(Block, f64)]) -> f64 {
    let m = rows.len();
    let Some(llt) = factor_innovation(&mut s, rows) else {
        return f64::NAN;
    };
    let sinv = llt.inverse();
    // Over the lower triangles (both symmetric), accumulated in f64 whatever T is: the sum has
    // m^2 terms.
    let mut gain = 0.0;
    for j in 0..m {
        let sc = sinv.col(j).try_as_col_major().expect("contiguous column");
        let sc = &sc.as_slice()[j..];
        let cc = &c[j * m + j..(j + 1) * m];
        let mut col = T::of(0.0);
        for (a, b) in sc[1..].iter().zip(&cc[1..]) {
            col += *a * *b;
        }
        gain += 2.0 * col.to_f64() + (sc[0] * cc[0]).to_f64();
    }
    gain
}

/// Adds the rows' noise (1 / information) to the lower triangle of H' P H'^T held in `s` and
/// factorises S = L L^T; None when S is not positive definite.
fn factor_innovation<T: GainScalar>(
    s: &mut [T],
    rows: &[(Block, f64)],
) -> Option<faer::linalg::solvers::Llt<T>> {
    let m = rows.len();
    for (j, (_, info)) in rows.iter().enumerate() {
        s[j + j * m] += T::of(1.0 / info);
    }
    MatRef::from_column_major_slice(s, m, m)
        .llt(Side::Lower)
        .ok()
}

/// The rows of H' as cell lists with their weights, and U, the sorted cells they cover.
struct BlockRows<T> {
    cells: Vec<Vec<usize>>,
    weights: Vec<T>,
    /// Number of cells covered.
    covered: usize,
    /// For each row, the positions of its cells among the covered cells.
    local: Vec<Vec<usize>>,
    /// The covered cells as runs of consecutive cells (start cell, length): rectangles cover
    /// runs along grid rows, so the gathers below are contiguous, vectorised copies.
    runs: Vec<(usize, usize)>,
}

impl<T: GainScalar> BlockRows<T> {
    fn new(grid: &Grid, rows: &[(Block, f64)]) -> Self {
        let cells: Vec<Vec<usize>> = rows
            .iter()
            .map(|(b, _)| b.indices(grid).collect())
            .collect();
        let weights = cells.iter().map(|c| T::of(1.0 / c.len() as f64)).collect();
        let mut covered: Vec<usize> = cells.iter().flatten().copied().collect();
        covered.sort_unstable();
        covered.dedup();
        let local = cells
            .iter()
            .map(|c| {
                c.iter()
                    .map(|x| covered.binary_search(x).expect("covered holds every cell"))
                    .collect()
            })
            .collect();
        let mut runs: Vec<(usize, usize)> = Vec::new();
        for &c in &covered {
            match runs.last_mut() {
                Some((start, len)) if *start + *len == c => *len += 1,
                _ => runs.push((c, 1)),
            }
        }
        Self {
            cells,
            weights,
            covered: covered.len(),
            local,
            runs,
        }
    }

    /// Writes the lower triangle of H' X H'^T (column-major m x m) for symmetric n x n X into
    /// `out`, reading X only at the covered rows of the rows' columns.
    fn project_lower(&self, n: usize, x: &[T], out: &mut [T]) {
        let m = self.cells.len();
        // t = X[U, :] h_j, one column j at a time (stays in L1).
        let mut t = vec![T::of(0.0); self.covered];
        for j in 0..m {
            t.fill(T::of(0.0));
            for &b in &self.cells[j] {
                let col = &x[b * n..(b + 1) * n];
                let mut off = 0;
                for &(start, len) in &self.runs {
                    for (d, v) in t[off..off + len].iter_mut().zip(&col[start..start + len]) {
                        *d += *v;
                    }
                    off += len;
                }
            }
            let wj = self.weights[j];
            for i in j..m {
                let mut acc = T::of(0.0);
                for &a in &self.local[i] {
                    acc += t[a];
                }
                out[i + j * m] = self.weights[i] * wj * acc;
            }
        }
    }

    /// [`BlockRows::project_lower`] for P and Q at once from their interleaved entries.
    fn project_lower_pair(&self, n: usize, pq: &[[T; 2]], s: &mut [T], c: &mut [T]) {
        let m = self.cells.len();
        let mut t = vec![[T::of(0.0); 2]; self.covered];
        for j in 0..m {
            t.fill([T::of(0.0); 2]);
            for &b in &self.cells[j] {
                let x = &pq[b * n..(b + 1) * n];
                let mut off = 0;
                for &(start, len) in &self.runs {
                    for (d, v) in t[off..off + len].iter_mut().zip(&x[start..start + len]) {
                        d[0] += v[0];
                        d[1] += v[1];
                    }
                    off += len;
                }
            }
            let wj = self.weights[j];
            for i in j..m {
                let (mut a0, mut a1) = (T::of(0.0), T::of(0.0));
                for &a in &self.local[i] {
                    a0 += t[a][0];
                    a1 += t[a][1];
                }
                let w = self.weights[i] * wj;
                s[i + j * m] = w * a0;
                c[i + j * m] = w * a1;
            }
        }
    }
}

/// Q = P D_I P: column j of Q is sum over i in I of P[:, i] P[i, j].
fn gram(cov: &[f64], n: usize, interesting: &[usize], par: Par) -> Vec<f64> {
    let k = interesting.len();
    // A = P[:, I] (n x k); Q = A A^T.
    let mut a = vec![0.0; n * k];
    for (c, &i) in interesting.iter().enumerate() {
        a[c * n..(c + 1) * n].copy_from_slice(&cov[i * n..(i + 1) * n]);
    }
    let am = MatRef::from_column_major_slice(&a, n, k);
    let mut q = vec![0.0; n * n];
    faer::linalg::matmul::matmul(
        MatMut::from_column_major_slice_mut(&mut q, n, n),
        Accum::Replace,
        am,
        am.transpose(),
        1.0,
        par,
    );
    symmetrise(&mut q, n);
    q
}

fn symmetrise(a: &mut [f64], m: usize) {
    for j in 0..m {
        for i in j + 1..m {
            let v = 0.5 * (a[i + j * m] + a[j + i * m]);
            a[i + j * m] = v;
            a[j + i * m] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use terrain_config::Config;
    use terrain_mapping::prior_map;

    fn setup(threshold: Option<f64>) -> (Grid, SensorModel, Vec<f64>, Vec<f64>) {
        let c = Config::paper_sim();
        let mut map = prior_map(&c, Par::Seq).unwrap();
        let sensor = SensorModel::from_config(&c.sensor);
        // Give the map some structure so the threshold set is a real subset.
        let blocks = sensor.capture_blocks(&map.grid, 4.0, -3.0, 12.0);
        let batch: Vec<_> = blocks
            .iter()
            .enumerate()
            .map(|(k, &block)| terrain_mapping::Measurement {
                block,
                value: if k % 3 == 0 { 0.1 } else { 0.8 },
                variance: sensor.variance(12.0),
            })
            .collect();
        map.fuse(&batch).unwrap();
        let _ = threshold;
        let cov = map.covariance().to_vec();
        (map.grid, sensor, map.mean, cov)
    }

    fn options(threshold: Option<f64>) -> ObjectiveOptions {
        ObjectiveOptions {
            kind: ObjectiveKind::Rate,
            threshold,
            max_measurements: 10,
            camera_rate_hz: 0.15,
            bounds: Bounds {
                min: [-15.0, -15.0, 1.0],
                max: [15.0, 15.0, 26.0],
            },
            bounds_check_dt_s: 0.1,
            precision: Precision::F64,
        }
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs().max(1e-300)
    }

    #[test]
    fn fast_gain_equals_naive_sequential_fusion() {
        for threshold in [None, Some(0.55)] {
            let (grid, sensor, mean, cov) = setup(threshold);
            for method in [GainMethod::Gram, GainMethod::Direct] {
                let ev = Evaluator::new(
                    MapView {
                        grid,
                        mean: &mean,
                        cov: &cov,
                    },
                    &sensor,
                    options(threshold),
                    TrajectoryOptions::PAPER,
                    method,
                    Par::Seq,
                );
                if threshold.is_some() {
                    let k = ev.interesting_cells().len();
                    assert!(k > 0 && k < grid.cells(), "threshold set has {k} cells");
                }
                let site_sets: Vec<Vec<[f64; 3]>> = vec![
                    vec![[7.5, 7.5, 8.66]],
                    // Repeats of one site merge; clipped footprints at the corner; all envelopes.
                    vec![[0.0, 0.0, 25.0], [0.0, 0.0, 25.0], [-14.0, -14.0, 3.0]],
                    vec![
                        [1.0, 2.0, 17.0],
                        [1.3, 2.2, 17.0],
                        [-5.0, 6.0, 9.0],
                        [12.0, -12.0, 1.0],
                        [1.0, 2.0, 17.0],
                    ],
                    (0..10)
                        .map(|k| [-12.0 + 2.5 * k as f64, 3.0 - k as f64, 2.0 + 2.4 * k as f64])
                        .collect(),
                ];
                for sites in &site_sets {
                    let fast = ev.gain(sites);
                    let naive = ev.gain_naive(sites);
                    assert!(
                        rel(fast, naive) < 1e-9,
                        "{method:?} {threshold:?} {sites:?}: fast {fast} naive {naive}"
                    );
                    assert!(fast > 0.0);
                }
            }
        }
    }

    #[test]
    fn start_conditioned_gain_equals_naive() {
        let (grid, sensor, mean, cov) = setup(Some(0.55));
        let start = [4.0, -3.0, 8.66];
        for precision in [Precision::F64, Precision::F32] {
            for method in [GainMethod::Gram, GainMethod::Direct] {
                let ev = Evaluator::with_start(
                    MapView {
                        grid,
                        mean: &mean,
                        cov: &cov,
                    },
                    &sensor,
                    ObjectiveOptions {
                        precision,
                        ..options(Some(0.55))
                    },
                    TrajectoryOptions::PAPER,
                    method,
                    start,
                    Par::Seq,
                )
                .unwrap();
                let tol = if precision == Precision::F64 {
                    1e-9
                } else {
                    1e-4
                };
                let site_sets: Vec<Vec<[f64; 3]>> = vec![
                    vec![start],
                    vec![start, start, [0.0, 0.0, 25.0]],
                    vec![
                        start,
                        [1.0, 2.0, 17.0],
                        [-5.0, 6.0, 3.0],
                        [12.0, -12.0, 1.0],
                    ],
                    // Not starting at the start: the unconditioned fallback.
                    vec![[1.0, 2.0, 17.0], start],
                ];
                for sites in &site_sets {
                    let (fast, naive) = (ev.gain(sites), ev.gain_naive(sites));
                    assert!(
                        rel(fast, naive) < tol,
                        "{precision:?} {method:?} {sites:?}: fast {fast} naive {naive}"
                    );
                }
                // A plan through waypoints from the start takes the conditioned path.
                let e = ev.evaluate(&[start, [0.0, 0.0, 12.0], [-6.0, -6.0, 20.0]]);
                assert!(e.feasible(), "{e:?}");
            }
        }
    }

    #[test]
    fn f32_gain_is_close_to_f64() {
        let (grid, sensor, mean, cov) = setup(Some(0.55));
        let mk = |precision| {
            Evaluator::new(
                MapView {
                    grid,
                    mean: &mean,
                    cov: &cov,
                },
                &sensor,
                ObjectiveOptions {
                    precision,
                    ..options(Some(0.55))
                },
                TrajectoryOptions::PAPER,
                GainMethod::Gram,
                Par::Seq,
            )
        };
        let (a, b) = (mk(Precision::F64), mk(Precision::F32));
        let sites = [
            [0.0, 0.0, 25.0],
            [3.0, -2.0, 17.0],
            [-6.0, 6.0, 9.0],
            [8.0, 8.0, 1.5],
        ];
        let (g64, g32) = (a.gain(&sites), b.gain(&sites));
        assert!(rel(g32, g64) < 1e-4, "f32 {g32} vs f64 {g64}");
        assert!(g32 != g64, "the f32 path must really run in f32");
    }

    #[test]
    fn parity_single_capture_gain() {
        let c = Config::paper_sim();
        let mut map = prior_map(&c, Par::Seq).unwrap();
        let cov = map.covariance().to_vec();
        let sensor = SensorModel::from_config(&c.sensor);
        let ev = Evaluator::new(
            MapView {
                grid: map.grid,
                mean: &map.mean,
                cov: &cov,
            },
            &sensor,
            options(None),
            TrajectoryOptions::PAPER,
            GainMethod::Gram,
            Par::Seq,
        );
        let g = ev.gain(&[[7.5, 7.5, 8.66]]);
        assert!((g - (387.3199 - 331.8561)).abs() < 2e-3, "gain {g}");
    }

    #[test]
    fn rate_objective_and_rejections() {
        let (grid, sensor, mean, cov) = setup(None);
        let mut opts = options(None);
        let ev = Evaluator::new(
            MapView {
                grid,
                mean: &mean,
                cov: &cov,
            },
            &sensor,
            opts.clone(),
            TrajectoryOptions::PAPER,
            GainMethod::Gram,
            Par::Seq,
        );
        let e = ev.evaluate(&[[7.5, 7.5, 8.66], [0.0, 0.0, 12.0], [-6.0, -6.0, 20.0]]);
        assert!(e.feasible(), "{e:?}");
        let sites = e.measurements;
        assert!(sites >= 1);
        assert!((e.value - e.gain / e.duration_s.max(1.0 / 0.15)).abs() < 1e-12);

        // Too long: a tour of the corners takes far more than 10 measurements at 0.15 Hz.
        opts.max_measurements = 2;
        let ev2 = Evaluator::new(
            MapView {
                grid,
                mean: &mean,
                cov: &cov,
            },
            &sensor,
            opts.clone(),
            TrajectoryOptions::PAPER,
            GainMethod::Gram,
            Par::Seq,
        );
        let long = ev2.evaluate(&[
            [7.5, 7.5, 8.66],
            [-14.0, -14.0, 5.0],
            [14.0, -14.0, 5.0],
            [14.0, 14.0, 5.0],
        ]);
        assert!(matches!(
            long.rejection,
            Some(Rejection::TooManyMeasurements(_))
        ));
        assert_eq!(long.value, f64::NEG_INFINITY);

        // Out of bounds: a waypoint beyond the box.
        let out = ev.evaluate(&[[7.5, 7.5, 8.66], [16.0, 0.0, 8.0]]);
        assert!(
            matches!(out.rejection, Some(Rejection::OutOfBounds { .. })),
            "{out:?}"
        );

        let exp = ObjectiveOptions {
            kind: ObjectiveKind::Exponential { lambda_per_s: 0.01 },
            ..options(None)
        };
        let ev3 = Evaluator::new(
            MapView {
                grid,
                mean: &mean,
                cov: &cov,
            },
            &sensor,
            exp,
            TrajectoryOptions::PAPER,
            GainMethod::Gram,
            Par::Seq,
        );
        let e3 = ev3.evaluate(&[[7.5, 7.5, 8.66], [0.0, 0.0, 12.0]]);
        assert!((e3.value - e3.gain * (-0.01 * e3.duration_s).exp()).abs() < 1e-12);
    }
}
