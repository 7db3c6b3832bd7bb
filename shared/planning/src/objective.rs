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
use terrain_config::{FlightConfig, ObjectiveForm, Precision};
use terrain_mapping::FusionError;
use terrain_mapping::fusion::{Workspace, predict_covariance_in_place};
use terrain_mapping::{Block, Grid, SensorModel};

mod gain;
mod trace;

pub use gain::batch_gain;
use gain::*;
use trace::*;
pub use trace::{GainScalar, Scratch};

/// An axis-aligned box in (x, y, altitude), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Bounds {
    /// The flight box of a config.
    pub fn of_flight(f: &FlightConfig) -> Self {
        Self {
            min: [f.x_min_m, f.y_min_m, f.altitude_min_m],
            max: [f.x_max_m, f.y_max_m, f.altitude_max_m],
        }
    }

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

impl ObjectiveOptions {
    /// The paper's rate objective in a config's flight box: interesting cells from mu_th = 0.4,
    /// at most 10 measurements, the bounds checked every 0.1 s.
    pub fn paper_rate(flight: &FlightConfig, precision: Precision) -> Self {
        Self {
            form: ObjectiveForm::Rate,
            lambda_per_s: 0.0,
            threshold: Some(0.4),
            max_measurements: 10,
            camera_rate_hz: flight.camera_rate_hz,
            bounds: Bounds::of_flight(flight),
            bounds_check_dt_s: 0.1,
            precision,
        }
    }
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
        predict_covariance_in_place(&ev.grid, &mut p1, &obs, &mut Workspace::default(), 1)?;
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
            if predict_covariance_in_place(&self.grid, &mut p, &obs, &mut ws, 1).is_err() {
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

#[cfg(test)]
pub(crate) mod tests {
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

    /// The paper preset's prior map, its covariance and its sensor.
    pub(crate) fn paper_prior_map() -> (terrain_mapping::GaussianMap, Vec<f64>, SensorModel) {
        let c = Config::paper_sim();
        let mut map = prior_map(&c, Par::Seq).unwrap();
        let cov = map.covariance().to_vec();
        (map, cov, SensorModel::from_config(&c.sensor))
    }

    fn view<'a>(grid: Grid, mean: &'a [f64], cov: &'a [f64]) -> MapView<'a> {
        MapView { grid, mean, cov }
    }

    /// Rate objective over the paper's flight box; the planner's tests use it too.
    pub(crate) fn options(threshold: Option<f64>) -> ObjectiveOptions {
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
                    view(grid, &mean, &cov),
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
                    view(grid, &mean, &cov),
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
                view(grid, &mean, &cov),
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
        let (map, cov, sensor) = paper_prior_map();
        let ev = Evaluator::new(
            view(map.grid, &map.mean, &cov),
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
        let evaluator = |opts: ObjectiveOptions| {
            let map = view(grid, &mean, &cov);
            Evaluator::new(
                map,
                &sensor,
                opts,
                TrajectoryOptions::PAPER,
                GainMethod::Gram,
                1,
            )
        };
        let ev = evaluator(opts.clone());
        let e = ev.evaluate(&[[7.5, 7.5, 8.66], [0.0, 0.0, 12.0], [-6.0, -6.0, 20.0]]);
        assert!(e.feasible(), "{e:?}");
        let sites = e.measurements;
        assert!(sites >= 1);
        assert!((e.value - e.gain / e.duration_s.max(1.0 / 0.15)).abs() < 1e-12);

        // Too long: a tour of the corners takes far more than 10 measurements at 0.15 Hz.
        opts.max_measurements = 2;
        let ev2 = evaluator(opts.clone());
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
        let ev3 = evaluator(exp);
        let e3 = ev3.evaluate(&[[7.5, 7.5, 8.66], [0.0, 0.0, 12.0]]);
        assert!((e3.value - e3.gain * (-0.01 * e3.duration_s).exp()).abs() < 1e-12);
    }
}
