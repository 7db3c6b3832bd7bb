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
//! then costs about M^3 flops instead of n^2 per predicted measurement.
//!
//! Every candidate of one replan starts at the UAV's position and captures there at t = 0, so that
//! capture is common to all of them. [`Evaluator::with_start`] fuses it once into P (and Q) per
//! replan; an evaluation then only factorises the rows of its other captures. Sequential fusion
//! equals batch fusion, so this stays exact, and with M the rows of a typical plan shrinking by a
//! footprint the M^3 cost roughly halves.

use crate::trajectory::{Trajectory, TrajectoryError, TrajectoryOptions};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::{Accum, MatMut, MatRef, Par, Side};
use terrain_config::{ObjectiveForm, Precision};
use terrain_mapping::FusionError;
use terrain_mapping::fusion::{Workspace, predict_covariance_in_place};
use terrain_mapping::{Block, Grid, SensorModel};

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
    /// How the information gain and the duration combine.
    pub form: ObjectiveForm,
    /// lambda of [`ObjectiveForm::Exponential`]; unused by the rate form.
    pub lambda_per_s: f64,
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
    Gram64(Gram<f64>),
    Gram32(Gram<f32>),
    Direct64(Vec<f64>),
    Direct32(Vec<f32>),
}

/// P and Q = P D_I P interleaved entry by entry, so one gather reads both, and their box sums
/// for the sensor's coarse factor (see [`Boxes`]).
struct Gram<T> {
    pq: Vec<[T; 2]>,
    boxes: Option<Boxes<T>>,
}

/// For the coarse factor f, with B the operator that sums the f x f block anchored at a cell:
/// X B^T and B X B^T for X = P and Q (interleaved as in [`Gram`]), both with their columns (the
/// anchors) in `phase` order. An entry of H' X H'^T between two full f x f rows is then one read
/// of B X B^T, and between a full row and a cell one read of X B^T, instead of f^4 or f^2 reads of
/// X. The gather is bound by memory traffic, and on the paper preset this cuts it about fourfold.
/// Built only when the sensor has one coarse factor and the two matrices fit in
/// [`Boxes::MAX_BYTES`].
struct Boxes<T> {
    f: usize,
    /// Row r of X B^T (the f x f box sums of X's row r), at anchors in `phase` order.
    xb: Vec<[T; 2]>,
    /// B X B^T, each column's entries in `phase` order.
    bxb: Vec<[T; 2]>,
    /// A cell's place when cells are grouped by (row mod f, col mod f), row-major within a group:
    /// one capture's blocks all share a phase, so its anchors sit side by side in this order and
    /// a row of X B^T or a column of B X B^T is read as one stream rather than one cache line per
    /// block.
    phase: Vec<usize>,
}

impl<T> Boxes<T> {
    /// Memory the two box-summed matrices may take (about 41 MB in f32 on the paper's n = 1600).
    const MAX_BYTES: usize = 256 << 20;
}

impl Prepared {
    fn new(cov: Vec<f64>, setup: &PrepareSetup<'_>) -> Self {
        match (setup.method, setup.precision) {
            (GainMethod::Gram, Precision::F64) => Self::Gram64(Gram::new(cov, setup)),
            (GainMethod::Gram, Precision::F32) => Self::Gram32(Gram::new(cov, setup)),
            (GainMethod::Direct, Precision::F64) => Self::Direct64(cov),
            (GainMethod::Direct, Precision::F32) => {
                Self::Direct32(cov.into_iter().map(|v| v as f32).collect())
            }
        }
    }

    fn gain(&self, grid: &Grid, interesting: &[usize], obs: &[(Block, f64)]) -> f64 {
        match self {
            Self::Gram64(g) => batch_gain_gram(grid, g, interesting, obs),
            Self::Gram32(g) => batch_gain_gram(grid, g, interesting, obs),
            Self::Direct64(p) => batch_gain(grid, p, interesting, obs),
            Self::Direct32(p) => batch_gain(grid, p, interesting, obs),
        }
    }
}

/// What [`Prepared::new`] needs besides the covariance.
struct PrepareSetup<'a> {
    grid: &'a Grid,
    interesting: &'a [usize],
    method: GainMethod,
    precision: Precision,
    /// Coarse downsampling factors of the sensor (> 1).
    factors: Vec<usize>,
    threads: usize,
}

impl<T: GainScalar> Gram<T> {
    fn new(cov: Vec<f64>, setup: &PrepareSetup<'_>) -> Self {
        let grid = setup.grid;
        let n = grid.cells();
        let q = gram(&cov, n, setup.interesting, setup.threads);
        let fits = 2 * n * n * std::mem::size_of::<[T; 2]>() <= Boxes::<T>::MAX_BYTES;
        let boxes = match setup.factors[..] {
            [f] if fits && f <= grid.rows && f <= grid.cols => {
                Some(Boxes::new(grid, &cov, &q, f, setup.threads))
            }
            _ => None,
        };
        let mut pq = vec![[T::of(0.0); 2]; n * n];
        for ((d, p), q) in pq.iter_mut().zip(cov).zip(q) {
            *d = [T::of(p), T::of(q)];
        }
        Self { pq, boxes }
    }
}

impl<T: GainScalar> Boxes<T> {
    /// Summed in f64, then rounded to T, a row at a time on `threads`. Entries whose block
    /// would leave the map stay zero: no row of H' is such a block.
    fn new(grid: &Grid, p: &[f64], q: &[f64], f: usize, threads: usize) -> Self {
        let n = grid.cells();
        let cols = grid.cols;
        let fits = |a: usize| a / cols + f <= grid.rows && a % cols + f <= cols;
        let anchors: Vec<usize> = (0..n).filter(|&a| fits(a)).collect();
        let block = |a: usize| (0..f).flat_map(move |dr| (0..f).map(move |dc| a + dr * cols + dc));
        let mut phase = vec![0; n];
        let mut next = 0;
        for pr in 0..f {
            for pc in 0..f {
                for r in (pr..grid.rows).step_by(f) {
                    for c in (pc..cols).step_by(f) {
                        phase[r * cols + c] = next;
                        next += 1;
                    }
                }
            }
        }
        let mut xb = vec![[T::of(0.0); 2]; n * n];
        let mut bxb = vec![[T::of(0.0); 2]; n * n];
        let rows: Vec<_> = xb
            .chunks_mut(n)
            .zip(bxb.chunks_mut(n))
            .enumerate()
            .collect();
        terrain_optim::parallel::for_each(threads, rows, |(r, (xb, bxb))| {
            // Row r of X B^T: box sums along X's row r (X is symmetric: also column r of B X).
            let (pr, qr) = (&p[r * n..(r + 1) * n], &q[r * n..(r + 1) * n]);
            for &a in &anchors {
                let v = block(a).fold([0.0; 2], |acc, b| [acc[0] + pr[b], acc[1] + qr[b]]);
                xb[phase[a]] = [T::of(v[0]), T::of(v[1])];
            }
            // Column r of B X B^T, for an anchor r: X's columns summed over block r, then boxed.
            if fits(r) {
                let mut col = vec![[0.0f64; 2]; n];
                for b in block(r) {
                    let (pb, qb) = (&p[b * n..(b + 1) * n], &q[b * n..(b + 1) * n]);
                    for ((d, x), y) in col.iter_mut().zip(pb).zip(qb) {
                        d[0] += x;
                        d[1] += y;
                    }
                }
                for &a in &anchors {
                    let v =
                        block(a).fold([0.0; 2], |acc, b| [acc[0] + col[b][0], acc[1] + col[b][1]]);
                    bxb[phase[a]] = [T::of(v[0]), T::of(v[1])];
                }
            }
        });
        Self { f, xb, bxb, phase }
    }

    /// The order [`Boxes::gather_lower`] wants its rows in: by class, full rows last and by
    /// phase.
    fn order(&self, grid: &Grid, b: &Block) -> (u8, usize, Block) {
        let class = self.class(b);
        let key = if class == 2 {
            self.phase[b.row * grid.cols + b.col]
        } else {
            0
        };
        (class, key, *b)
    }

    /// 0: a block clipped at a footprint's edge, 1: a single cell, 2: a full f x f row.
    fn class(&self, b: &Block) -> u8 {
        if b.rows == self.f && b.cols == self.f {
            2
        } else if b.rows == 1 && b.cols == 1 {
            1
        } else {
            0
        }
    }

    /// The lower triangles of H' P H'^T into `s` and of H' Q H'^T into `c` (column-major m x m),
    /// for rows in [`Boxes::order`]. Every entry below a full row is one read per cell of the
    /// column's row, streamed along a row of X B^T or a column of B X B^T; entries against a
    /// single cell are one read of X per cell, along X's rows; only entries between two clipped
    /// rows sum over both rows' cells.
    fn gather_lower(
        &self,
        grid: &Grid,
        pq: &[[T; 2]],
        rows: &[(Block, f64)],
        s: &mut [T],
        c: &mut [T],
    ) {
        let n = grid.cells();
        let m = rows.len();
        let partial = rows.partition_point(|r| self.class(&r.0) < 2);
        let key: Vec<usize> = rows[partial..]
            .iter()
            .map(|(b, _)| self.phase[b.row * grid.cols + b.col])
            .collect();
        // Single cells follow the clipped rows; below the coarse envelope they are most rows.
        let clipped = rows[..partial].partition_point(|r| self.class(&r.0) == 0);
        let clipped_cells: Vec<Vec<usize>> = rows[..clipped]
            .iter()
            .map(|(b, _)| b.indices(grid).collect())
            .collect();
        let single: Vec<usize> = rows[clipped..partial]
            .iter()
            .map(|(b, _)| b.row * grid.cols + b.col)
            .collect();
        let cells = |j: usize| -> &[usize] {
            match clipped_cells.get(j) {
                Some(c) => c,
                None => std::slice::from_ref(&single[j - clipped]),
            }
        };
        let weight = |j: usize| T::of(1.0 / rows[j].0.cells() as f64);
        let sum_pair = |a: [T; 2], b: [T; 2]| [a[0] + b[0], a[1] + b[1]];
        let mut acc = vec![[T::of(0.0); 2]; m - partial];
        let mut acc1 = vec![[T::of(0.0); 2]; partial - clipped];
        for j in 0..partial {
            let wj = weight(j);
            let (sj, cj) = (&mut s[j * m..(j + 1) * m], &mut c[j * m..(j + 1) * m]);
            for i in j..clipped {
                let v = cells(j).iter().fold([T::of(0.0); 2], |a, &b| {
                    let x = &pq[b * n..(b + 1) * n];
                    cells(i).iter().fold(a, |a, &d| sum_pair(a, x[d]))
                });
                let w = wj * weight(i);
                sj[i] = w * v[0];
                cj[i] = w * v[1];
            }
            // Against single cells: one read of X per cell of row j, along X's rows.
            let i0 = j.max(clipped);
            let (acc1, at) = (&mut acc1[i0 - clipped..], &single[i0 - clipped..]);
            acc1.fill([T::of(0.0); 2]);
            for &b in cells(j) {
                let x = &pq[b * n..(b + 1) * n];
                for (d, &a) in acc1.iter_mut().zip(at) {
                    *d = sum_pair(*d, x[a]);
                }
            }
            for ((d, e), v) in sj[i0..partial]
                .iter_mut()
                .zip(&mut cj[i0..partial])
                .zip(acc1.iter())
            {
                *d = wj * v[0];
                *e = wj * v[1];
            }
            acc.fill([T::of(0.0); 2]);
            for &b in cells(j) {
                let xb = &self.xb[b * n..(b + 1) * n];
                for (d, &k) in acc.iter_mut().zip(&key) {
                    *d = sum_pair(*d, xb[k]);
                }
            }
            let w = wj * T::of(1.0 / (self.f * self.f) as f64);
            for ((d, e), v) in sj[partial..].iter_mut().zip(&mut cj[partial..]).zip(&acc) {
                *d = w * v[0];
                *e = w * v[1];
            }
        }
        let w = T::of(1.0 / (self.f * self.f * self.f * self.f) as f64);
        for j in partial..m {
            let a = rows[j].0.row * grid.cols + rows[j].0.col;
            let bxb = &self.bxb[a * n..(a + 1) * n];
            let (sj, cj) = (&mut s[j * m..(j + 1) * m], &mut c[j * m..(j + 1) * m]);
            for ((d, e), &k) in sj[j..]
                .iter_mut()
                .zip(&mut cj[j..])
                .zip(&key[j - partial..])
            {
                let v = bxb[k];
                *d = w * v[0];
                *e = w * v[1];
            }
        }
    }
}

impl<'a> Evaluator<'a> {
    /// Prepares a replan on a snapshot (mean and covariance). The threshold set is taken from this
    /// mean, as the authors' objective does. `threads` share the precomputation (0: all cores); it
    /// is split into fixed slabs, so the result does not depend on the count.
    pub fn new(
        map: MapView<'a>,
        sensor: &'a SensorModel,
        options: ObjectiveOptions,
        trajectory: TrajectoryOptions,
        method: GainMethod,
        threads: usize,
    ) -> Self {
        let mut ev = Self::bare(map, sensor, options, trajectory);
        // Direct in f64 reads the snapshot itself.
        if !(method == GainMethod::Direct && ev.options.precision == Precision::F64) {
            let prepared = Prepared::new(ev.cov.to_vec(), &ev.setup(method, threads));
            ev.prepared = Some(prepared);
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
        threads: usize,
    ) -> Result<Self, FusionError> {
        let mut ev = Self::bare(map, sensor, options, trajectory);
        let n = ev.grid.cells();
        let mut p1 = ev.cov.to_vec();
        let obs = ev.observations(start);
        predict_covariance_in_place(&ev.grid, &mut p1, &obs, &mut Workspace::default(), Par::Seq)?;
        let gain0 = ev
            .interesting
            .iter()
            .map(|&i| ev.cov[i * n + i] - p1[i * n + i])
            .sum();
        let prepared = Prepared::new(p1, &ev.setup(method, threads));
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

    fn setup(&self, method: GainMethod, threads: usize) -> PrepareSetup<'_> {
        let mut factors: Vec<usize> = self
            .sensor
            .envelopes
            .iter()
            .map(|e| e.1)
            .filter(|&f| f > 1)
            .collect();
        factors.sort_unstable();
        factors.dedup();
        PrepareSetup {
            grid: &self.grid,
            interesting: &self.interesting,
            method,
            precision: self.options.precision,
            factors,
            threads: match threads {
                0 => std::thread::available_parallelism().map_or(1, |t| t.get()),
                t => t,
            },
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
        match self.options.form {
            ObjectiveForm::Rate => gain / duration_s.max(1.0 / self.options.camera_rate_hz),
            ObjectiveForm::Exponential => gain * (-self.options.lambda_per_s * duration_s).exp(),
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
    /// Runs `f` with an idle [`Scratch`] for this type.
    fn with_scratch<R>(f: impl FnOnce(&mut Scratch<Self>) -> R) -> R;
}

impl GainScalar for f64 {
    fn of(x: f64) -> Self {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
    fn with_scratch<R>(f: impl FnOnce(&mut Scratch<Self>) -> R) -> R {
        static POOL: ScratchPool<f64> = ScratchPool::new();
        POOL.with(f)
    }
}

impl GainScalar for f32 {
    fn of(x: f64) -> Self {
        x as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn with_scratch<R>(f: impl FnOnce(&mut Scratch<Self>) -> R) -> R {
        static POOL: ScratchPool<f32> = ScratchPool::new();
        POOL.with(f)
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
    let h = BlockRows::<T>::new(grid, &rows);
    let mut s = vec![T::of(0.0); m * m];
    let mut t = vec![T::of(0.0); h.covered];
    h.gather_lower(&mut t, cov, |at, w, v| s[at] = w * v);
    let k = interesting.len();
    let mut f = vec![T::of(0.0); k * m];
    for j in 0..m {
        let dst = &mut f[j * k..(j + 1) * k];
        for &b in h.cells(j) {
            let col = &cov[b * n..(b + 1) * n];
            for (d, &i) in dst.iter_mut().zip(interesting) {
                *d += col[i];
            }
        }
        for d in dst.iter_mut() {
            *d *= h.weights[j];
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
fn batch_gain_gram<T: GainScalar>(
    grid: &Grid,
    gram: &Gram<T>,
    interesting: &[usize],
    obs: &[(Block, f64)],
) -> f64 {
    let rows = merge_rows(obs);
    let m = rows.len();
    if m == 0 || interesting.is_empty() {
        return 0.0;
    }
    T::with_scratch(|scratch| match &gram.boxes {
        Some(boxes) => {
            let mut rows = rows;
            rows.sort_unstable_by_key(|r| boxes.order(grid, &r.0));
            scratch.reserve(m, 0);
            boxes.gather_lower(grid, &gram.pq, &rows, &mut scratch.s, &mut scratch.c);
            trace_of_solve(scratch, &rows)
        }
        None => {
            let h = BlockRows::<T>::new(grid, &rows);
            scratch.reserve(m, h.covered);
            let Scratch { s, c, t, .. } = scratch;
            h.gather_lower(t, &gram.pq, |at, w, v: [T; 2]| {
                s[at] = w * v[0];
                c[at] = w * v[1];
            });
            trace_of_solve(scratch, &rows)
        }
    })
}

/// Columns eliminated per step of [`trace_of_solve`]: wide enough that the rank-k updates run
/// near the matrix-product rate, narrow enough that the step's own small solves stay cheap.
const STEP: usize = 64;

/// tr(S^-1 C) for S = (lower of) H' P H'^T plus the rows' noise and C symmetric, both in the
/// scratch's lower triangles (both are overwritten).
///
/// Block elimination: with S = [S11 S12; S21 S22], L11 L11^T = S11 and L21 = S21 L11^-T,
/// tr(S^-1 C) = tr(L11^-1 C11 L11^-T) + tr(T^-1 C~), where T = S22 - L21 L21^T is the Schur
/// complement and C~ = C22 - (L21 W + W^T L21^T), W = L11^-1 C12 - Z L21^T / 2 and
/// Z = L11^-1 C11 L11^-T; then the same on (T, C~). About m^3 flops, as for forming S^-1, but
/// nearly all of them in rank-64 updates of lower triangles, which faer runs half as fast again
/// as its triangular inverse and triangular product; nothing is allocated.
fn trace_of_solve<T: GainScalar>(scratch: &mut Scratch<T>, rows: &[(Block, f64)]) -> f64 {
    use faer::linalg::matmul::matmul;
    use faer::linalg::matmul::triangular::{BlockStructure, matmul as lower_matmul};
    use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
    use faer::reborrow::{Reborrow, ReborrowMut};
    let m = rows.len();
    let Scratch { s, c, x, stack, .. } = scratch;
    let (s, c) = (&mut s[..m * m], &mut c[..m * m]);
    for (j, (_, info)) in rows.iter().enumerate() {
        s[j + j * m] += T::of(1.0 / info);
    }
    let mut sm = MatMut::from_column_major_slice_mut(s, m, m);
    let mut cm = MatMut::from_column_major_slice_mut(c, m, m);
    let mut gain = 0.0;
    let mut k0 = 0;
    while k0 < m {
        let b = STEP.min(m - k0);
        let rest = m - k0;
        let (s11, _, mut s21, mut s22) = sm
            .rb_mut()
            .submatrix_mut(k0, k0, rest, rest)
            .split_at_mut(b, b);
        let (c11, _, mut c21, mut c22) = cm
            .rb_mut()
            .submatrix_mut(k0, k0, rest, rest)
            .split_at_mut(b, b);
        let mut l11 = s11;
        if faer::linalg::cholesky::llt::factor::cholesky_in_place(
            l11.rb_mut(),
            Default::default(),
            Par::Seq,
            MemStack::new(stack),
            Default::default(),
        )
        .is_err()
        {
            return f64::NAN;
        }
        let l11 = l11.rb();
        // Z = L11^-1 C11 L11^-T, from C11's lower triangle made whole.
        let mut z = MatMut::from_column_major_slice_mut(&mut x[..b * b], b, b);
        for j in 0..b {
            for i in j..b {
                let v = c11[(i, j)];
                z[(i, j)] = v;
                z[(j, i)] = v;
            }
        }
        solve_lower_triangular_in_place(l11, z.rb_mut(), Par::Seq);
        solve_lower_triangular_in_place(l11, z.rb_mut().transpose_mut(), Par::Seq);
        for j in 0..b {
            gain += z[(j, j)].to_f64();
        }
        if b == rest {
            break;
        }
        // L21 = S21 L11^-T, then C21 := W^T = C21 L11^-T - L21 Z / 2.
        solve_lower_triangular_in_place(l11, s21.rb_mut().transpose_mut(), Par::Seq);
        solve_lower_triangular_in_place(l11, c21.rb_mut().transpose_mut(), Par::Seq);
        matmul(
            c21.rb_mut(),
            Accum::Add,
            s21.rb(),
            z.rb(),
            T::of(-0.5),
            Par::Seq,
        );
        let (l21, w_t) = (s21.rb(), c21.rb());
        lower_matmul(
            s22.rb_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            l21,
            BlockStructure::Rectangular,
            l21.transpose(),
            BlockStructure::Rectangular,
            T::of(-1.0),
            Par::Seq,
        );
        for (lhs, rhs) in [(l21, w_t), (w_t, l21)] {
            lower_matmul(
                c22.rb_mut(),
                BlockStructure::TriangularLower,
                Accum::Add,
                lhs,
                BlockStructure::Rectangular,
                rhs.transpose(),
                BlockStructure::Rectangular,
                T::of(-1.0),
                Par::Seq,
            );
        }
        k0 += b;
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

/// One evaluation's buffers for [`batch_gain_gram`], grown to the largest evaluation they have
/// seen and reused: an evaluation neither allocates nor zeroes its m x m matrices (page faults
/// and memset were a tenth of an evaluation before).
pub struct Scratch<T> {
    s: Vec<T>,
    c: Vec<T>,
    x: Vec<T>,
    t: Vec<[T; 2]>,
    /// Workspace of the Cholesky factorisation of one diagonal block.
    stack: MemBuffer,
}

impl<T: GainScalar> Scratch<T> {
    fn new() -> Self {
        Self {
            s: Vec::new(),
            c: Vec::new(),
            x: Vec::new(),
            t: Vec::new(),
            stack: MemBuffer::new(
                faer::linalg::cholesky::llt::factor::cholesky_in_place_scratch::<T>(
                    STEP,
                    Par::Seq,
                    Default::default(),
                ),
            ),
        }
    }

    fn reserve(&mut self, m: usize, covered: usize) {
        for (v, len) in [
            (&mut self.s, m * m),
            (&mut self.c, m * m),
            (&mut self.x, STEP * STEP),
        ] {
            if v.len() < len {
                v.resize(len, T::of(0.0));
            }
        }
        if self.t.len() < covered {
            self.t.resize(covered, [T::of(0.0); 2]);
        }
        // Debug builds poison what an evaluation must overwrite before reading, so a read of a
        // stale entry (the upper triangles are never written) turns the tests' gains into NaN.
        if cfg!(debug_assertions) {
            for v in [&mut self.s, &mut self.c, &mut self.x] {
                v.fill(T::of(f64::NAN));
            }
            self.t.fill([T::of(f64::NAN); 2]);
        }
    }
}

/// Idle [`Scratch`]es, one per evaluation running at once. A pool rather than thread-locals: the
/// planner's workers are scoped threads that live for one CMA-ES generation, and fresh buffers
/// each generation cost page faults on every m x m matrix again.
struct ScratchPool<T>(std::sync::Mutex<Vec<Scratch<T>>>);

impl<T: GainScalar> ScratchPool<T> {
    const fn new() -> Self {
        Self(std::sync::Mutex::new(Vec::new()))
    }

    fn with<R>(&self, f: impl FnOnce(&mut Scratch<T>) -> R) -> R {
        // A poisoned pool (a panic mid-evaluation elsewhere) only costs fresh buffers.
        let taken = self.0.lock().ok().and_then(|mut p| p.pop());
        let mut scratch = taken.unwrap_or_else(Scratch::new);
        let r = f(&mut scratch);
        if let Ok(mut p) = self.0.lock() {
            p.push(scratch);
        }
        r
    }
}

/// An entry of the matrices gathered: one value, or P's and Q's side by side.
trait Lane<T>: Copy {
    fn plus(self, o: Self) -> Self;
}

impl<T: GainScalar> Lane<T> for T {
    fn plus(self, o: Self) -> Self {
        self + o
    }
}

impl<T: GainScalar> Lane<T> for [T; 2] {
    fn plus(self, o: Self) -> Self {
        [self[0] + o[0], self[1] + o[1]]
    }
}

/// The rows of H' as cell lists with their weights, and U, the sorted cells they cover.
struct BlockRows<T> {
    /// Cells of the map.
    n: usize,
    /// Row j's map cells are `cells[ptr[j]..ptr[j + 1]]`, ascending; `local` holds their
    /// positions in U alongside.
    ptr: Vec<usize>,
    cells: Vec<usize>,
    local: Vec<usize>,
    weights: Vec<T>,
    /// |U|, the cells covered.
    covered: usize,
    /// U as runs of consecutive cells (start cell, length, position in U): rectangles cover runs
    /// along grid rows, so the gathers below are contiguous copies.
    runs: Vec<(usize, usize, usize)>,
    /// The lowest position in U of any cell of rows j.. (rows are sorted by their first cell, so
    /// this is close to row j's own): the lower triangle's column j needs nothing below it.
    from: Vec<usize>,
}

impl<T: GainScalar> BlockRows<T> {
    fn new(grid: &Grid, rows: &[(Block, f64)]) -> Self {
        let n = grid.cells();
        let mut ptr = Vec::with_capacity(rows.len() + 1);
        ptr.push(0);
        let mut cells = Vec::new();
        let mut weights = Vec::with_capacity(rows.len());
        let mut seen = vec![false; n];
        for (b, _) in rows {
            let before = cells.len();
            cells.extend(b.indices(grid));
            for &x in &cells[before..] {
                seen[x] = true;
            }
            weights.push(T::of(1.0 / (cells.len() - before) as f64));
            ptr.push(cells.len());
        }
        let mut position = vec![usize::MAX; n];
        let mut covered = 0;
        let mut runs: Vec<(usize, usize, usize)> = Vec::new();
        for (x, _) in seen.iter().enumerate().filter(|s| *s.1) {
            position[x] = covered;
            match runs.last_mut() {
                Some((start, len, _)) if *start + *len == x => *len += 1,
                _ => runs.push((x, 1, covered)),
            }
            covered += 1;
        }
        let local: Vec<usize> = cells.iter().map(|&x| position[x]).collect();
        let mut from = vec![0; rows.len()];
        let mut low = usize::MAX;
        for j in (0..rows.len()).rev() {
            low = low.min(
                local[ptr[j]..ptr[j + 1]]
                    .iter()
                    .copied()
                    .min()
                    .unwrap_or(low),
            );
            from[j] = low;
        }
        Self {
            n,
            ptr,
            cells,
            local,
            weights,
            covered,
            runs,
            from,
        }
    }

    fn cells(&self, j: usize) -> &[usize] {
        &self.cells[self.ptr[j]..self.ptr[j + 1]]
    }

    /// Calls `emit(i + j m, w_i w_j, sum)` for every i >= j, with sum the sum of X (n x n,
    /// symmetric) over row i's cells times row j's cells: the lower triangle of H' X H'^T
    /// (column-major m x m), reading X only at the covered rows of row j's columns, and of those
    /// only the ones the lower triangle needs. `t` holds at least |U| entries; nothing in it is
    /// read before written.
    fn gather_lower<E: Lane<T>>(&self, t: &mut [E], x: &[E], mut emit: impl FnMut(usize, T, E)) {
        let n = self.n;
        let m = self.weights.len();
        for j in 0..m {
            let p0 = self.from[j];
            // The first run reaching position p0.
            let r0 = self.runs.partition_point(|&(_, len, off)| off + len <= p0);
            let runs = &self.runs[r0..];
            let mut copy = |col: &[E], add: bool| {
                for &(start, len, off) in runs {
                    let skip = p0.saturating_sub(off);
                    let dst = &mut t[off + skip..off + len];
                    let src = &col[start + skip..start + len];
                    if add {
                        for (d, v) in dst.iter_mut().zip(src) {
                            *d = d.plus(*v);
                        }
                    } else {
                        dst.copy_from_slice(src);
                    }
                }
            };
            for (k, &b) in self.cells(j).iter().enumerate() {
                copy(&x[b * n..(b + 1) * n], k > 0);
            }
            let wj = self.weights[j];
            for i in j..m {
                let mut at = self.local[self.ptr[i]..self.ptr[i + 1]].iter();
                let first = t[*at.next().expect("a row covers a cell")];
                let sum = at.fold(first, |acc, &a| acc.plus(t[a]));
                emit(i + j * m, self.weights[i] * wj, sum);
            }
        }
    }
}

/// Q = P D_I P: column j of Q is sum over i in I of P[:, i] P[i, j]. Computed in slabs of
/// columns shared among `threads`; the slabs are fixed, so Q is the same for any thread count.
fn gram(cov: &[f64], n: usize, interesting: &[usize], threads: usize) -> Vec<f64> {
    const SLAB: usize = 128;
    let k = interesting.len();
    // A = P[:, I] (n x k); Q = A A^T.
    let mut a = vec![0.0; n * k];
    for (c, &i) in interesting.iter().enumerate() {
        a[c * n..(c + 1) * n].copy_from_slice(&cov[i * n..(i + 1) * n]);
    }
    let am = MatRef::from_column_major_slice(&a, n, k);
    let mut q = vec![0.0; n * n];
    let slabs: Vec<(usize, &mut [f64])> = q.chunks_mut(SLAB * n).enumerate().collect();
    // Q is symmetric: each slab computes its columns from the diagonal down (half the flops),
    // and the upper triangle is mirrored afterwards.
    terrain_optim::parallel::for_each(threads, slabs, |(s, out)| {
        let (c0, cols) = (s * SLAB, out.len() / n);
        faer::linalg::matmul::matmul(
            MatMut::from_column_major_slice_mut(out, n, cols).subrows_mut(c0, n - c0),
            Accum::Replace,
            am.subrows(c0, n - c0),
            am.subrows(c0, cols).transpose(),
            1.0,
            Par::Seq,
        );
    });
    mirror_lower(&mut q, n);
    q
}

/// Copies the strict lower triangle of column-major m x m `a` onto its upper one, in tiles so
/// both sides stay in cache.
fn mirror_lower(a: &mut [f64], m: usize) {
    const T: usize = 64;
    for jb in (0..m).step_by(T) {
        for ib in (jb..m).step_by(T) {
            for j in jb..(jb + T).min(m) {
                for i in ib.max(j + 1)..(ib + T).min(m) {
                    a[j + i * m] = a[i + j * m];
                }
            }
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
            form: ObjectiveForm::Rate,
            lambda_per_s: 0.0,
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

    /// An evaluator conditioned on `start` with the 0.55 threshold.
    #[allow(clippy::too_many_arguments)]
    fn conditioned<'a>(
        grid: Grid,
        sensor: &'a SensorModel,
        mean: &'a [f64],
        cov: &'a [f64],
        precision: Precision,
        method: GainMethod,
        start: [f64; 3],
        threads: usize,
    ) -> Evaluator<'a> {
        Evaluator::with_start(
            MapView { grid, mean, cov },
            sensor,
            ObjectiveOptions {
                precision,
                ..options(Some(0.55))
            },
            TrajectoryOptions::PAPER,
            method,
            start,
            threads,
        )
        .unwrap()
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs().max(1e-300)
    }

    /// Rows of single cells down the first column, with these informations.
    fn cell_rows(info: Vec<f64>) -> Vec<(Block, f64)> {
        info.into_iter()
            .enumerate()
            .map(|(j, v)| {
                let b = Block {
                    row: j,
                    col: 0,
                    rows: 1,
                    cols: 1,
                };
                (b, v)
            })
            .collect()
    }

    /// The blocked elimination against a dense solve, for sizes below, at and across the step
    /// width, with a C that is symmetric but indefinite (the method must not assume C >= 0).
    #[test]
    fn trace_of_solve_equals_a_dense_solve() {
        use faer::linalg::solvers::Solve;
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for m in [1, 2, STEP - 1, STEP, STEP + 1, 2 * STEP + 5] {
            let a = faer::Mat::<f64>::from_fn(m, m + 3, |_, _| rng.random_range(-1.0..1.0));
            let s = &a * a.transpose();
            let c = faer::Mat::<f64>::from_fn(m, m, |_, _| rng.random_range(-1.0..1.0));
            let c = &c + c.transpose();
            let rows = cell_rows((0..m).map(|_| rng.random_range(0.5..4.0)).collect());
            let mut noisy = s.clone();
            for (j, (_, info)) in rows.iter().enumerate() {
                noisy[(j, j)] += 1.0 / info;
            }
            let want: f64 = {
                let x = noisy.llt(Side::Lower).unwrap().solve(&c);
                (0..m).map(|j| x[(j, j)]).sum()
            };
            let mut scratch = Scratch::<f64>::new();
            scratch.reserve(m, 0);
            for j in 0..m {
                for i in j..m {
                    scratch.s[i + j * m] = s[(i, j)];
                    scratch.c[i + j * m] = c[(i, j)];
                }
            }
            let got = trace_of_solve(&mut scratch, &rows);
            assert!(
                (got - want).abs() <= 1e-10 * (1.0 + want.abs()),
                "m {m}: blocked {got}, dense {want}"
            );
        }
    }

    /// S not positive definite in the first or a later elimination step gives NaN, as a failed
    /// factorisation always has, never a partial trace.
    #[test]
    fn trace_of_solve_is_nan_when_s_is_not_positive_definite() {
        let m = STEP + 6;
        for bad in [3, STEP + 2] {
            // Noise -2 on one row: its pivot is 1 - 2 < 0.
            let rows = cell_rows((0..m).map(|j| if j == bad { -0.5 } else { 1.0 }).collect());
            let mut scratch = Scratch::<f64>::new();
            scratch.reserve(m, 0);
            for j in 0..m {
                for i in j..m {
                    let v = if i == j { 1.0 } else { 0.0 };
                    scratch.s[i + j * m] = v;
                    scratch.c[i + j * m] = v;
                }
            }
            let got = trace_of_solve(&mut scratch, &rows);
            assert!(got.is_nan(), "row {bad} not positive: got {got}");
        }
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
                    1,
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
                let ev = conditioned(grid, &sensor, &mean, &cov, precision, method, start, 1);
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

    /// The box-summed gather meets every kind of row: full 2 x 2 blocks of two phases, blocks
    /// clipped to 1 x 2, 2 x 1 and 1 x 1 at a footprint's far edges, and single cells; and the
    /// fallback without boxes (a sensor with two coarse factors) agrees too.
    #[test]
    fn box_summed_gather_equals_naive_for_every_row_kind() {
        let (grid, sensor, mean, cov) = setup(None);
        let sites = [
            [0.4, -1.1, 14.0],
            [3.0, 2.6, 12.5],
            [-7.0, 5.0, 4.0],
            [9.9, -9.2, 11.0],
        ];
        let blocks: Vec<Block> = sites
            .iter()
            .flat_map(|p| sensor.capture_blocks(&grid, p[0], p[1], p[2]))
            .collect();
        for shape in [(2, 2), (1, 2), (2, 1), (1, 1)] {
            assert!(
                blocks.iter().any(|b| (b.rows, b.cols) == shape),
                "no {shape:?} row among the test captures"
            );
        }
        let phases: std::collections::BTreeSet<_> = blocks
            .iter()
            .filter(|b| b.cells() == 4)
            .map(|b| (b.row % 2, b.col % 2))
            .collect();
        assert!(
            phases.len() >= 2,
            "full blocks of one phase only: {phases:?}"
        );
        let two_factors = SensorModel {
            envelopes: vec![(10.0, 2), (13.0, 3)],
            ..sensor.clone()
        };
        for (sensor, boxed) in [(&sensor, true), (&two_factors, false)] {
            for precision in [Precision::F64, Precision::F32] {
                let ev = Evaluator::new(
                    MapView {
                        grid,
                        mean: &mean,
                        cov: &cov,
                    },
                    sensor,
                    ObjectiveOptions {
                        precision,
                        ..options(None)
                    },
                    TrajectoryOptions::PAPER,
                    GainMethod::Gram,
                    1,
                );
                let has_boxes = match &ev.prepared {
                    Some(Prepared::Gram64(g)) => g.boxes.is_some(),
                    Some(Prepared::Gram32(g)) => g.boxes.is_some(),
                    _ => false,
                };
                assert_eq!(has_boxes, boxed);
                let tol = if precision == Precision::F64 {
                    1e-9
                } else {
                    1e-4
                };
                for k in 1..=sites.len() {
                    let (fast, naive) = (ev.gain(&sites[..k]), ev.gain_naive(&sites[..k]));
                    assert!(
                        rel(fast, naive) < tol,
                        "boxes {boxed} {precision:?} {k} sites: fast {fast} naive {naive}"
                    );
                }
            }
        }
    }

    /// The precomputation is split into fixed slabs, so the worker count cannot change a bit.
    #[test]
    fn gains_do_not_depend_on_the_thread_count() {
        let (grid, sensor, mean, cov) = setup(Some(0.55));
        let sites = [
            [7.5, 7.5, 8.66],
            [0.0, 0.0, 25.0],
            [3.0, -2.0, 17.0],
            [-6.0, 6.0, 9.0],
        ];
        let gains: Vec<Vec<u64>> = [1, 2, 3]
            .into_iter()
            .map(|threads| {
                let ev = conditioned(
                    grid,
                    &sensor,
                    &mean,
                    &cov,
                    Precision::F32,
                    GainMethod::Gram,
                    sites[0],
                    threads,
                );
                (1..=sites.len())
                    .map(|k| ev.gain(&sites[..k]).to_bits())
                    .collect()
            })
            .collect();
        assert_eq!(gains[0], gains[1]);
        assert_eq!(gains[0], gains[2]);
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
                1,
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
            1,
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
            1,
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
            1,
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
            form: ObjectiveForm::Exponential,
            lambda_per_s: 0.01,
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
            1,
        );
        let e3 = ev3.evaluate(&[[7.5, 7.5, 8.66], [0.0, 0.0, 12.0]]);
        assert!((e3.value - e3.gain * (-0.01 * e3.duration_s).exp()).abs() < 1e-12);
    }
}
