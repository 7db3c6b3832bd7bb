//! The RIG-tree baseline (Hollinger and Sukhatme 2014), in the adaptive receding-horizon form of
//! the paper's comparison (Section VI): grow a tree from the UAV's position, fly the root path of
//! its best node, then grow a new tree from where that path ends.
//!
//! Vertices are control waypoints. A node's path is the minimum-derivative polynomial through the
//! waypoints from the root to it, and its value is the informative objective of that whole
//! polynomial with all its predicted measurements, gain * e^(-lambda T)
//! ([`ObjectiveForm::Exponential`]). One iteration:
//!
//! 1. sample a point uniformly in the sampling box;
//! 2. take the open node nearest to it and steer from there towards the sample by at most the
//!    step, giving `x_feasible`;
//! 3. for the open nodes within the near radius of `x_feasible` (all of them, or only the nearest,
//!    see [`RigTreeExpansion`]) steer from each towards `x_feasible` by at most the step and add a
//!    child there, scored through its whole root path;
//! 4. a child whose path is infeasible (leaves the flight bounds, takes too many measurements, no
//!    polynomial) is dropped; a child whose path lasts longer than the budget is kept but closed:
//!    it is never extended nor chosen.
//!
//! A path's duration is the sum of its heuristic segment times, so it is known before the
//! polynomial is solved; closed children cost no evaluation.
//!
//! After the iterations the plan is the root path of the best node within the budget. The caller
//! flies it and plans again from [`RigTreePlan::end`]; nothing of the old tree is kept.

use crate::objective::{Bounds, Evaluation, Evaluator, GainMethod, MapView, ObjectiveOptions};
use crate::planner::hover;
use crate::trajectory::{
    Trajectory, TrajectoryError, TrajectoryOptions, TrajectorySolver, segment_time,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use terrain_config::{ObjectiveForm, RigTreeExpansion};
use terrain_mapping::{FusionError, SensorModel};

/// The near-radius scale of the authors' code, metres: their `50*(log(n+1)/n+1)^1/3` parses in
/// MATLAB as (50 / 3) (log(n + 1) / n + 1), not as the cube root RRT* would take.
pub const PAPER_NEAR_RADIUS_SCALE_M: f64 = 50.0 / 3.0;

/// One RIG-tree replan.
#[derive(Debug, Clone, PartialEq)]
pub struct RigTreeSettings {
    /// Sampling iterations per tree (500 in the paper).
    pub iterations: usize,
    /// Longest edge, metres (10 in the paper).
    pub steer_step_m: f64,
    /// The near radius for a tree of n nodes is this times (ln(n + 1) / n + 1), metres
    /// ([`PAPER_NEAR_RADIUS_SCALE_M`] in the paper).
    pub near_radius_scale_m: f64,
    /// lambda of the objective gain * e^(-lambda T) (0.01 in the paper); the evaluator must use
    /// the exponential form with `lambda_per_s` ([`RigTreeSettings::objective_matches`]).
    pub lambda_per_s: f64,
    /// Flight time left, seconds: nodes whose path lasts longer are closed.
    pub budget_s: f64,
    /// Where samples are drawn (the 3-D flight box; min may equal max on an axis).
    pub sampling_bounds: Bounds,
    /// Which open nodes near `x_feasible` get a child. [`RigTreeExpansion::EveryNear`] (Hollinger
    /// and Sukhatme's algorithm, here without their pruning) multiplies the tree each iteration
    /// while the radius spans most of the box: with the paper's constants on the paper map, 16
    /// iterations already make 3000 nodes. [`RigTreeExpansion::NearestOnly`] is what the
    /// authors' MATLAB benchmark ran: its loop `for i = 1:size(neighbors_idx)` over a row vector
    /// visits the first neighbour only, and `rangesearch` sorts neighbours by distance.
    pub expansion: RigTreeExpansion,
    /// Stop growing the tree after this many evaluations (None: no limit). A safeguard for
    /// [`RigTreeExpansion::EveryNear`], whose evaluations per iteration grow with the tree.
    pub max_evaluations: Option<usize>,
    pub seed: u64,
}

impl RigTreeSettings {
    /// The paper's constants (500 iterations, 10 m steps, the authors' radius, lambda = 0.01, the
    /// box [-15, 15]^2 x [1, 26] m) with the authors' [`RigTreeExpansion::NearestOnly`].
    pub fn paper(budget_s: f64, seed: u64) -> Self {
        Self {
            iterations: 500,
            steer_step_m: 10.0,
            near_radius_scale_m: PAPER_NEAR_RADIUS_SCALE_M,
            lambda_per_s: 0.01,
            budget_s,
            sampling_bounds: Bounds {
                min: [-15.0, -15.0, 1.0],
                max: [15.0, 15.0, 26.0],
            },
            expansion: RigTreeExpansion::NearestOnly,
            max_evaluations: None,
            seed,
        }
    }

    /// Whether an evaluator scores the objective the tree needs: the exponential form with this
    /// `lambda_per_s`.
    pub fn objective_matches(&self, objective: &ObjectiveOptions) -> bool {
        objective.form == ObjectiveForm::Exponential && objective.lambda_per_s == self.lambda_per_s
    }

    /// The near radius of a tree with `nodes` nodes (at least 1), metres.
    pub fn near_radius_m(&self, nodes: usize) -> f64 {
        let n = nodes.max(1) as f64;
        self.near_radius_scale_m * ((n + 1.0).ln() / n + 1.0)
    }

    /// Checks every setting.
    pub fn validate(&self) -> Result<(), RigTreeError> {
        if self.iterations == 0 {
            return Err(RigTreeError::NoIterations);
        }
        for (name, value) in [
            ("steer_step_m", self.steer_step_m),
            ("near_radius_scale_m", self.near_radius_scale_m),
            ("budget_s", self.budget_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(RigTreeError::NotPositive { name, value });
            }
        }
        if !(self.lambda_per_s.is_finite() && self.lambda_per_s >= 0.0) {
            return Err(RigTreeError::InvalidLambda(self.lambda_per_s));
        }
        if self.max_evaluations == Some(0) {
            return Err(RigTreeError::NoEvaluations);
        }
        let Bounds { min, max } = self.sampling_bounds;
        if !(0..3).all(|k| min[k].is_finite() && max[k].is_finite() && min[k] <= max[k]) {
            return Err(RigTreeError::InvalidBounds { min, max });
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RigTreeError {
    #[error("RIG-tree iterations must be at least 1")]
    NoIterations,
    #[error("RIG-tree {name} is {value}; it must be finite and positive")]
    NotPositive { name: &'static str, value: f64 },
    #[error("RIG-tree lambda_per_s is {0}; it must be finite and non-negative")]
    InvalidLambda(f64),
    #[error("RIG-tree max_evaluations must be at least 1 when set")]
    NoEvaluations,
    #[error("RIG-tree sampling bounds {min:?} .. {max:?}: need finite min <= max on every axis")]
    InvalidBounds { min: [f64; 3], max: [f64; 3] },
    #[error("RIG-tree start {0:?} has a non-finite coordinate")]
    NonFiniteStart([f64; 3]),
    #[error(
        "the evaluator scores {found:?} with lambda_per_s = {found_lambda_per_s}; RIG-tree \
         needs the exponential form with lambda_per_s = {lambda_per_s}"
    )]
    ObjectiveMismatch {
        found: ObjectiveForm,
        found_lambda_per_s: f64,
        lambda_per_s: f64,
    },
    #[error("trajectory: {0}")]
    Trajectory(#[from] TrajectoryError),
    #[error("conditioning on the start capture: {0}")]
    Fusion(#[from] FusionError),
}

/// The chosen path of one tree and how it was found.
#[derive(Debug, Clone)]
pub struct RigTreePlan {
    /// The root path of the best node, `start` first; just `[start]` on a fallback.
    pub waypoints: Vec<[f64; 3]>,
    /// The polynomial through `waypoints` (a hover for one camera period on a fallback).
    pub trajectory: Trajectory,
    pub evaluation: Evaluation,
    /// Iterations run (fewer than asked when `max_evaluations` stopped the tree).
    pub iterations: usize,
    /// Objective evaluations (calls of the evaluator), rejected ones included.
    pub evaluations: usize,
    /// Children dropped as infeasible (by the evaluator or the polynomial solver).
    pub rejected: usize,
    /// Nodes of the final tree, the root and closed nodes included.
    pub nodes: usize,
    /// Nodes closed for exceeding the budget.
    pub closed: usize,
    /// Building the evaluator ([`rig_tree_replan`] only), seconds.
    pub precompute_s: f64,
    /// Growing the tree, seconds.
    pub plan_s: f64,
    /// Set when no node was feasible within the budget and a hover was planned instead.
    pub fallback: Option<String>,
}

impl RigTreePlan {
    /// Where the path ends: the root of the next tree once this plan is flown in full.
    pub fn end(&self) -> [f64; 3] {
        *self
            .waypoints
            .last()
            .expect("a plan has at least its start")
    }
}

struct Node {
    position: [f64; 3],
    parent: Option<usize>,
    /// Duration of the root path, seconds.
    duration_s: f64,
}

/// Grows one RIG-tree rooted at `start` and returns the root path of its best node.
///
/// The evaluator must score the exponential form with the settings' `lambda_per_s` (see
/// [`RigTreeSettings::objective_matches`]; else [`RigTreeError::ObjectiveMismatch`]). Build it with [`Evaluator::with_start`] at `start`: every
/// scored path begins there, so the shared first capture is fused once (or use
/// [`rig_tree_replan`], which does). Its `max_measurements` bounds the tree: a child whose root
/// path takes more captures is dropped, so with the paper's limit of 10 the tree stops at paths of
/// about 10 camera periods whatever the budget. To let the budget be the only horizon, set it to
/// at least `budget_s * camera_rate_hz + 1`. (The authors' code applied the limit of 10.)
///
/// Deterministic for a seed; single-threaded.
pub fn rig_tree_plan(
    evaluator: &Evaluator<'_>,
    settings: &RigTreeSettings,
    start: [f64; 3],
) -> Result<RigTreePlan, RigTreeError> {
    settings.validate()?;
    if start.iter().any(|c| !c.is_finite()) {
        return Err(RigTreeError::NonFiniteStart(start));
    }
    if !settings.objective_matches(&evaluator.options) {
        return Err(RigTreeError::ObjectiveMismatch {
            found: evaluator.options.form,
            found_lambda_per_s: evaluator.options.lambda_per_s,
            lambda_per_s: settings.lambda_per_s,
        });
    }
    let opts = evaluator.trajectory;
    opts.validate_limits()?;
    let mut solver = TrajectorySolver::new(&opts)?;
    let t0 = Instant::now();

    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mut nodes = vec![Node {
        position: start,
        parent: None,
        duration_s: 0.0,
    }];
    let mut open: Vec<usize> = vec![0];
    let mut best: Option<(usize, Evaluation, Trajectory)> = None;
    let (mut iterations, mut evaluations, mut rejected, mut closed) = (0, 0, 0, 0);
    let mut path: Vec<[f64; 3]> = Vec::new();
    let mut near: Vec<usize> = Vec::new();
    let b = settings.sampling_bounds;
    let step = settings.steer_step_m;

    'grow: for _ in 0..settings.iterations {
        if settings
            .max_evaluations
            .is_some_and(|cap| evaluations >= cap)
        {
            break;
        }
        iterations += 1;
        let sample: [f64; 3] = [0, 1, 2].map(|k| rng.random_range(b.min[k]..=b.max[k]));
        // The root never closes (a positive budget), so `open` is never empty.
        let nearest = nearest_of(&nodes, &open, sample).expect("the root stays open");
        let x_feasible = steer(nodes[nearest].position, sample, step);
        let radius = settings.near_radius_m(nodes.len());
        near.clear();
        match settings.expansion {
            RigTreeExpansion::EveryNear => near.extend(
                open.iter()
                    .copied()
                    .filter(|&i| dist(nodes[i].position, x_feasible) <= radius),
            ),
            RigTreeExpansion::NearestOnly => near.extend(
                nearest_of(&nodes, &open, x_feasible)
                    .filter(|&i| dist(nodes[i].position, x_feasible) <= radius),
            ),
        }
        for &parent in &near {
            if settings
                .max_evaluations
                .is_some_and(|cap| evaluations >= cap)
            {
                break 'grow;
            }
            let from = nodes[parent].position;
            let x_new = steer(from, x_feasible, step);
            let d = dist(from, x_new);
            // A zero-length edge adds nothing to fly.
            if d <= 1e-9 {
                continue;
            }
            // The polynomial's duration is this same sum of segment times.
            let duration_s =
                nodes[parent].duration_s + segment_time(d, opts.max_speed_mps, opts.max_accel_mps2);
            let close = |nodes: &mut Vec<Node>, closed: &mut usize| {
                nodes.push(Node {
                    position: x_new,
                    parent: Some(parent),
                    duration_s,
                });
                *closed += 1;
            };
            if duration_s > settings.budget_s {
                close(&mut nodes, &mut closed);
                continue;
            }
            root_path(&nodes, parent, &mut path);
            path.push(x_new);
            let Ok(traj) = solver.through(&path) else {
                rejected += 1;
                continue;
            };
            if traj.duration() > settings.budget_s {
                close(&mut nodes, &mut closed);
                continue;
            }
            evaluations += 1;
            let e = evaluator.evaluate_trajectory(&traj);
            if !e.feasible() || !e.value.is_finite() {
                rejected += 1;
                continue;
            }
            let id = nodes.len();
            nodes.push(Node {
                position: x_new,
                parent: Some(parent),
                duration_s,
            });
            open.push(id);
            if best.as_ref().is_none_or(|(_, be, _)| e.value > be.value) {
                best = Some((id, e, traj));
            }
        }
    }

    let plan_s = t0.elapsed().as_secs_f64();
    let node_count = nodes.len();
    let (waypoints, trajectory, evaluation, fallback) = match best {
        Some((id, e, traj)) => {
            root_path(&nodes, id, &mut path);
            (path, traj, e, None)
        }
        None => {
            let period = 1.0 / evaluator.options.camera_rate_hz;
            let e = Evaluation {
                value: 0.0,
                gain: 0.0,
                duration_s: period,
                measurements: 1,
                rejection: None,
            };
            (
                vec![start],
                hover(start, evaluator.options.camera_rate_hz, &opts)?,
                e,
                Some(
                    "no feasible RIG-tree node within the budget; hovering for one camera period"
                        .into(),
                ),
            )
        }
    };
    Ok(RigTreePlan {
        waypoints,
        trajectory,
        evaluation,
        iterations,
        evaluations,
        rejected,
        nodes: node_count,
        closed,
        precompute_s: 0.0,
        plan_s,
        fallback,
    })
}

/// [`rig_tree_plan`] on a map snapshot: builds the evaluator with [`Evaluator::with_start`] at
/// `start`, scoring `objective` with its form replaced by the exponential form with the
/// settings' `lambda_per_s` (see [`rig_tree_plan`] on `max_measurements`).
pub fn rig_tree_replan(
    map: MapView<'_>,
    sensor: &SensorModel,
    objective: &ObjectiveOptions,
    trajectory: TrajectoryOptions,
    gain_method: GainMethod,
    settings: &RigTreeSettings,
    start: [f64; 3],
) -> Result<RigTreePlan, RigTreeError> {
    settings.validate()?;
    if start.iter().any(|c| !c.is_finite()) {
        return Err(RigTreeError::NonFiniteStart(start));
    }
    let t0 = Instant::now();
    let evaluator = Evaluator::with_start(
        map,
        sensor,
        ObjectiveOptions {
            form: ObjectiveForm::Exponential,
            lambda_per_s: settings.lambda_per_s,
            ..objective.clone()
        },
        trajectory,
        gain_method,
        start,
        0,
    )?;
    let precompute_s = t0.elapsed().as_secs_f64();
    let mut plan = rig_tree_plan(&evaluator, settings, start)?;
    plan.precompute_s = precompute_s;
    Ok(plan)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    let (dx, dy, dz) = (b[0] - a[0], b[1] - a[1], b[2] - a[2]);
    (dx * dx + dy * dy + dz * dz).sqrt()
}

/// At most `step` from `from` towards `to`.
fn steer(from: [f64; 3], to: [f64; 3], step: f64) -> [f64; 3] {
    let d = dist(from, to);
    if d <= step {
        to
    } else {
        let s = step / d;
        [0, 1, 2].map(|k| from[k] + s * (to[k] - from[k]))
    }
}

/// The open node nearest to `p` (the first on ties).
fn nearest_of(nodes: &[Node], open: &[usize], p: [f64; 3]) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for &i in open {
        let d = dist(nodes[i].position, p);
        if best.is_none_or(|(_, bd)| d < bd) {
            best = Some((i, d));
        }
    }
    best.map(|(i, _)| i)
}

/// The waypoints from the root to `node`, into `out`.
fn root_path(nodes: &[Node], node: usize, out: &mut Vec<[f64; 3]>) {
    out.clear();
    let mut at = Some(node);
    while let Some(i) = at {
        out.push(nodes[i].position);
        at = nodes[i].parent;
    }
    out.reverse();
}

#[cfg(test)]
mod tests {
    use super::*;
    use terrain_config::Config;
    use terrain_config::Precision;
    use terrain_mapping::{GaussianMap, Par, prior_map};

    /// The quick config's 16 x 16 prior (n = 256), its sensor and flight box.
    struct Setup {
        map: GaussianMap,
        cov: Vec<f64>,
        sensor: SensorModel,
        bounds: Bounds,
        camera_rate_hz: f64,
        start: [f64; 3],
    }

    fn setup() -> Setup {
        let c = Config::from_toml_str(include_str!("../../../configs/quick.toml"), "quick")
            .expect("quick.toml parses");
        let mut map = prior_map(&c, Par::Seq).expect("prior");
        let cov = map.covariance().to_vec();
        let f = &c.flight;
        Setup {
            sensor: SensorModel::from_config(&c.sensor),
            cov,
            map,
            bounds: Bounds {
                min: [f.x_min_m, f.y_min_m, f.altitude_min_m],
                max: [f.x_max_m, f.y_max_m, f.altitude_max_m],
            },
            camera_rate_hz: f.camera_rate_hz,
            start: [f.start_x_m, f.start_y_m, f.start_altitude_m],
        }
    }

    fn trajectory_options() -> TrajectoryOptions {
        TrajectoryOptions {
            max_speed_mps: 4.0,
            ..TrajectoryOptions::PAPER
        }
    }

    /// Large enough that the budget, not the capture count, bounds the tree.
    fn objective(s: &Setup, settings: &RigTreeSettings) -> ObjectiveOptions {
        ObjectiveOptions {
            form: ObjectiveForm::Exponential,
            lambda_per_s: settings.lambda_per_s,
            threshold: Some(0.4),
            max_measurements: (settings.budget_s * s.camera_rate_hz).ceil() as usize + 1,
            camera_rate_hz: s.camera_rate_hz,
            bounds: s.bounds,
            bounds_check_dt_s: 0.1,
            precision: Precision::F64,
        }
    }

    fn view(s: &Setup) -> MapView<'_> {
        MapView {
            grid: s.map.grid,
            mean: &s.map.mean,
            cov: &s.cov,
        }
    }

    /// A plan from the start with a fresh evaluator.
    fn plan(s: &Setup, st: &RigTreeSettings) -> RigTreePlan {
        rig_tree_plan(&evaluator(s, st), st, s.start).unwrap()
    }

    fn evaluator<'a>(s: &'a Setup, settings: &RigTreeSettings) -> Evaluator<'a> {
        Evaluator::with_start(
            view(s),
            &s.sensor,
            objective(s, settings),
            trajectory_options(),
            GainMethod::Gram,
            s.start,
            1,
        )
        .expect("start capture")
    }

    /// The paper's settings scaled to the 16 m map (steps and radius about half).
    fn settings(s: &Setup, expansion: RigTreeExpansion) -> RigTreeSettings {
        RigTreeSettings {
            iterations: 40,
            steer_step_m: 5.0,
            near_radius_scale_m: 5.0,
            budget_s: 25.0,
            sampling_bounds: s.bounds,
            expansion,
            ..RigTreeSettings::paper(25.0, 11)
        }
    }

    fn assert_flown_inside(traj: &Trajectory, b: &Bounds) {
        let dt = 0.01;
        let steps = (traj.duration() / dt).ceil() as usize;
        for k in 0..=steps {
            let p = traj.position((k as f64 * dt).min(traj.duration()));
            assert!(
                (0..3)
                    .all(|i| p[i] >= b.min[i] - Bounds::SLACK_M
                        && p[i] <= b.max[i] + Bounds::SLACK_M),
                "t = {} s: {p:?} outside {b:?}",
                k as f64 * dt
            );
        }
    }

    #[test]
    fn plan_stays_in_bounds_and_budget() {
        let s = setup();
        for expansion in [RigTreeExpansion::NearestOnly, RigTreeExpansion::EveryNear] {
            let st = settings(&s, expansion);
            let ev = evaluator(&s, &st);
            let p = rig_tree_plan(&ev, &st, s.start).unwrap();
            assert!(p.fallback.is_none(), "{expansion:?}: {:?}", p.fallback);
            assert_eq!(p.waypoints[0], s.start);
            assert!(p.waypoints.len() >= 2);
            assert!(p.evaluation.feasible());
            assert!(p.evaluation.value > 0.0);
            // The returned trajectory is the polynomial through the waypoints, scored as is.
            let again = Trajectory::through(&p.waypoints, &trajectory_options()).unwrap();
            assert_eq!(again, p.trajectory);
            assert_eq!(ev.evaluate(&p.waypoints), p.evaluation);
            assert!(p.trajectory.duration() <= st.budget_s, "{expansion:?}");
            assert!((p.evaluation.duration_s - p.trajectory.duration()).abs() < 1e-12);
            assert_flown_inside(&p.trajectory, &s.bounds);
            // Each edge is at most one step.
            for w in p.waypoints.windows(2) {
                assert!(dist(w[0], w[1]) <= st.steer_step_m + 1e-9);
            }
            assert_eq!(p.iterations, st.iterations);
            assert!(p.evaluations >= 1);
            assert_eq!(p.end(), *p.waypoints.last().unwrap());
            match expansion {
                RigTreeExpansion::NearestOnly => {
                    assert!(p.evaluations <= st.iterations);
                    assert!(p.nodes <= st.iterations + 1);
                }
                RigTreeExpansion::EveryNear => assert!(p.evaluations > st.iterations),
            }
        }
    }

    #[test]
    fn a_short_budget_closes_nodes_and_keeps_the_plan_within_it() {
        let s = setup();
        let st = RigTreeSettings {
            budget_s: 6.0,
            ..settings(&s, RigTreeExpansion::EveryNear)
        };
        let p = plan(&s, &st);
        assert!(p.closed > 0, "{p:?}");
        assert!(p.fallback.is_none());
        assert!(p.trajectory.duration() <= 6.0);
        assert_flown_inside(&p.trajectory, &s.bounds);

        // Below the shortest possible edge every child closes: hover, feasible, no evaluation.
        let st = RigTreeSettings {
            budget_s: 0.005,
            ..settings(&s, RigTreeExpansion::NearestOnly)
        };
        let p = plan(&s, &st);
        assert!(p.fallback.is_some());
        assert_eq!(p.waypoints, vec![s.start]);
        assert_eq!(p.evaluations, 0);
        assert_eq!(p.closed + 1, p.nodes);
        assert!(p.evaluation.feasible());
        assert_eq!(p.trajectory.position(0.0), s.start);
    }

    #[test]
    fn the_capture_limit_drops_long_paths() {
        let s = setup();
        let st = settings(&s, RigTreeExpansion::EveryNear);
        let ev = Evaluator::with_start(
            view(&s),
            &s.sensor,
            ObjectiveOptions {
                max_measurements: 4,
                ..objective(&s, &st)
            },
            trajectory_options(),
            GainMethod::Gram,
            s.start,
            1,
        )
        .unwrap();
        let p = rig_tree_plan(&ev, &st, s.start).unwrap();
        assert!(p.rejected > 0);
        assert!(p.evaluation.measurements <= 4);
        assert!(p.trajectory.duration() < 4.0 / s.camera_rate_hz);
    }

    #[test]
    fn beats_random_paths_of_the_same_length() {
        let s = setup();
        let st = RigTreeSettings {
            iterations: 150,
            ..settings(&s, RigTreeExpansion::NearestOnly)
        };
        let ev = evaluator(&s, &st);
        let p = rig_tree_plan(&ev, &st, s.start).unwrap();
        let edges = p.waypoints.len() - 1;
        // Seeded random walks with as many edges of at most one step each, kept when feasible
        // within the budget.
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let mut random = Vec::new();
        while random.len() < 40 {
            let mut w = vec![s.start];
            for _ in 0..edges {
                let target = [0, 1, 2].map(|k| rng.random_range(s.bounds.min[k]..=s.bounds.max[k]));
                w.push(steer(*w.last().unwrap(), target, st.steer_step_m));
            }
            let e = ev.evaluate(&w);
            if e.feasible() && e.duration_s <= st.budget_s {
                random.push(e.value);
            }
        }
        random.sort_by(f64::total_cmp);
        // Better than three in four of them.
        let q3 = random[random.len() * 3 / 4];
        assert!(
            p.evaluation.value > q3,
            "RIG-tree {} vs random paths' upper quartile {q3}",
            p.evaluation.value
        );
    }

    #[test]
    fn same_seed_same_plan() {
        let s = setup();
        for expansion in [RigTreeExpansion::NearestOnly, RigTreeExpansion::EveryNear] {
            let st = settings(&s, expansion);
            let ev = evaluator(&s, &st);
            let a = rig_tree_plan(&ev, &st, s.start).unwrap();
            let b = rig_tree_plan(&ev, &st, s.start).unwrap();
            assert_eq!(a.waypoints, b.waypoints);
            assert_eq!(a.evaluation, b.evaluation);
            assert_eq!(
                (a.evaluations, a.rejected, a.nodes, a.closed),
                (b.evaluations, b.rejected, b.nodes, b.closed)
            );
            let other = RigTreeSettings { seed: 12, ..st };
            let c = rig_tree_plan(&ev, &other, s.start).unwrap();
            assert_ne!(a.waypoints, c.waypoints, "{expansion:?}");
        }
    }

    #[test]
    fn replan_builds_the_same_evaluator() {
        let s = setup();
        let st = settings(&s, RigTreeExpansion::NearestOnly);
        let ev = evaluator(&s, &st);
        let a = rig_tree_plan(&ev, &st, s.start).unwrap();
        // Whatever form the caller's options carry, the replan scores the exponential form.
        let b = rig_tree_replan(
            view(&s),
            &s.sensor,
            &ObjectiveOptions {
                form: ObjectiveForm::Rate,
                lambda_per_s: 0.0,
                ..objective(&s, &st)
            },
            trajectory_options(),
            GainMethod::Gram,
            &st,
            s.start,
        )
        .unwrap();
        assert_eq!(a.waypoints, b.waypoints);
        assert_eq!(a.evaluation, b.evaluation);
        assert!(b.precompute_s >= 0.0);
    }

    #[test]
    fn the_evaluation_cap_stops_the_tree() {
        let s = setup();
        let st = RigTreeSettings {
            max_evaluations: Some(15),
            ..settings(&s, RigTreeExpansion::EveryNear)
        };
        let p = plan(&s, &st);
        assert_eq!(p.evaluations, 15);
        assert!(p.iterations < st.iterations);
    }

    #[test]
    fn bad_settings_are_errors() {
        let s = setup();
        let good = settings(&s, RigTreeExpansion::NearestOnly);
        let ev = evaluator(&s, &good);
        let bad = [
            RigTreeSettings {
                iterations: 0,
                ..good.clone()
            },
            RigTreeSettings {
                steer_step_m: 0.0,
                ..good.clone()
            },
            RigTreeSettings {
                steer_step_m: -1.0,
                ..good.clone()
            },
            RigTreeSettings {
                steer_step_m: f64::NAN,
                ..good.clone()
            },
            RigTreeSettings {
                near_radius_scale_m: 0.0,
                ..good.clone()
            },
            RigTreeSettings {
                budget_s: f64::INFINITY,
                ..good.clone()
            },
            RigTreeSettings {
                budget_s: 0.0,
                ..good.clone()
            },
            RigTreeSettings {
                max_evaluations: Some(0),
                ..good.clone()
            },
            RigTreeSettings {
                sampling_bounds: Bounds {
                    min: [1.0, 0.0, 0.0],
                    max: [0.0, 1.0, 1.0],
                },
                ..good.clone()
            },
        ];
        for st in &bad {
            let err = rig_tree_plan(&ev, st, s.start).unwrap_err();
            assert!(!err.to_string().is_empty());
        }
        assert!(matches!(
            rig_tree_plan(&ev, &bad[0], s.start),
            Err(RigTreeError::NoIterations)
        ));
        assert!(matches!(
            rig_tree_plan(&ev, &bad[1], s.start),
            Err(RigTreeError::NotPositive {
                name: "steer_step_m",
                ..
            })
        ));
        // lambda differing from the evaluator's objective.
        let other = RigTreeSettings {
            lambda_per_s: 0.02,
            ..good.clone()
        };
        assert!(matches!(
            rig_tree_plan(&ev, &other, s.start),
            Err(RigTreeError::ObjectiveMismatch { .. })
        ));
        assert!(matches!(
            rig_tree_plan(&ev, &good, [f64::NAN, 0.0, 4.0]),
            Err(RigTreeError::NonFiniteStart(_))
        ));
    }

    #[test]
    fn helpers() {
        let st = RigTreeSettings::paper(200.0, 0);
        let r1 = st.near_radius_m(1);
        assert!((r1 - 50.0 / 3.0 * (2f64.ln() + 1.0)).abs() < 1e-12);
        assert!(st.near_radius_m(1000) < r1 && st.near_radius_m(1000) > 50.0 / 3.0);
        assert_eq!(steer([0.0; 3], [3.0, 4.0, 0.0], 10.0), [3.0, 4.0, 0.0]);
        assert_eq!(steer([0.0; 3], [30.0, 40.0, 0.0], 10.0), [6.0, 8.0, 0.0]);
    }
}
