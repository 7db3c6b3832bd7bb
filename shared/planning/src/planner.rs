//! One replan (Alg. 1): the greedy lattice search, then optionally an optimiser on the waypoints:
//! CMA-ES (the paper's method), or the interior-point or Bayesian-optimisation baseline.
//!
//! Every refiner searches the same box (the free waypoints' coordinates within the flight
//! bounds, 12 variables on the paper preset) and starts from the lattice solution; its result is
//! flown unless it cannot be, or scores lower than the lattice solution and
//! `never_worse_than_lattice` is set.

use crate::lattice::{GreedyInputs, build_lattice, greedy_search};
use crate::objective::{Evaluation, Evaluator, GainMethod, MapView, ObjectiveOptions};
use crate::trajectory::{Trajectory, TrajectoryError, TrajectoryOptions};
use std::time::Instant;
use terrain_config::{BoConfig, BoCost, CmaesResult, FlightConfig, IpConfig, Precision};
use terrain_mapping::{FusionError, Grid, SensorModel};
use terrain_optim::OptimError;
use terrain_optim::bayes_opt::{self, BayesOptOptions};
use terrain_optim::cmaes::{CmaesOptions, minimize_with_cost};
use terrain_optim::interior_point::{self, InteriorPointOptions};

/// The optimiser that refines the lattice solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refiner {
    /// Lattice search only.
    None,
    Cmaes,
    /// The interior-point baseline ([`terrain_optim::interior_point`], the paper's `fmincon`).
    InteriorPoint,
    /// The Bayesian-optimisation baseline ([`terrain_optim::bayes_opt`]).
    Bayes,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CmaesSettings {
    pub population: usize,
    pub max_iterations: usize,
    /// Initial step per coordinate of each waypoint (x, y, altitude), metres.
    pub step_m: [f64; 3],
    /// Worker threads for the population (0: all cores).
    pub threads: usize,
    pub result: CmaesResult,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReplanSettings {
    /// Control waypoints N, the UAV's position included.
    pub waypoints: usize,
    pub lattice: Vec<[f64; 3]>,
    pub objective: ObjectiveOptions,
    pub trajectory: TrajectoryOptions,
    /// The authors' lattice search scores the whole trace; true counts only interesting cells.
    pub lattice_uses_threshold: bool,
    /// Fly the lattice solution when the refiner's result scores lower (a deviation: the authors
    /// flew the optimiser's result whatever its score).
    pub never_worse_than_lattice: bool,
    pub cmaes: CmaesSettings,
    /// The interior-point refiner (`objective_precision` overrides the objective's).
    pub ip: IpConfig,
    pub bo: BoConfig,
    pub gain_method: GainMethod,
}

impl ReplanSettings {
    /// The paper's CMA-ES replan on a config's map and flight (the benchmarks' set-up): five
    /// control points, the lattice at 1, 9, 17 and 25 m with 16 points at the lowest,
    /// [`ObjectiveOptions::paper_rate`], and lambda = 25 for 45 generations with steps of 3 m
    /// (4 m in altitude) on `threads` (0: all cores).
    pub fn paper_cmaes(
        grid: &Grid,
        sensor: &SensorModel,
        flight: &FlightConfig,
        precision: Precision,
        threads: usize,
    ) -> Self {
        let objective = ObjectiveOptions::paper_rate(flight, precision);
        Self {
            waypoints: 5,
            lattice: build_lattice(grid, sensor, &objective.bounds, &[1.0, 9.0, 17.0, 25.0], 16),
            objective,
            trajectory: TrajectoryOptions::PAPER,
            lattice_uses_threshold: false,
            never_worse_than_lattice: false,
            cmaes: CmaesSettings {
                population: 25,
                max_iterations: 45,
                step_m: [3.0, 3.0, 4.0],
                threads,
                result: Default::default(),
            },
            ip: Default::default(),
            bo: Default::default(),
            gain_method: GainMethod::Gram,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("lattice search: {0}")]
    Fusion(#[from] FusionError),
    #[error("trajectory: {0}")]
    Trajectory(#[from] TrajectoryError),
    /// `optimiser` is "CMA-ES", "interior point" or "Bayesian optimisation".
    #[error("{optimiser}: {source}")]
    Optimiser {
        optimiser: &'static str,
        source: OptimError,
    },
}

fn optimiser_error(optimiser: &'static str) -> impl Fn(OptimError) -> PlanError {
    move |source| PlanError::Optimiser { optimiser, source }
}

/// A chosen plan and how it was found.
#[derive(Debug, Clone)]
pub struct Plan {
    pub waypoints: Vec<[f64; 3]>,
    pub trajectory: Trajectory,
    pub evaluation: Evaluation,
    pub lattice_waypoints: Vec<[f64; 3]>,
    pub lattice_evaluation: Evaluation,
    /// Objective evaluations of the optimiser (the lattice's single-capture scores not included).
    pub evaluations: usize,
    pub lattice_evaluations: usize,
    pub precompute_s: f64,
    pub lattice_s: f64,
    pub optimise_s: f64,
    /// Set when no candidate was feasible and a shorter or hovering plan was flown instead.
    pub fallback: Option<String>,
}

/// Plans from `start` on a map snapshot.
pub fn replan(
    refiner: Refiner,
    settings: &ReplanSettings,
    map: MapView<'_>,
    sensor: &SensorModel,
    start: [f64; 3],
    seed: u64,
) -> Result<Plan, PlanError> {
    let t0 = Instant::now();
    let mut objective = settings.objective.clone();
    if refiner == Refiner::InteriorPoint
        && let Some(p) = settings.ip.objective_precision
    {
        objective.precision = p;
    }
    let precision = objective.precision;
    // Lattice-only scores one plan: no per-replan precomputation pays off.
    let evaluator = if refiner == Refiner::None {
        Evaluator::new(
            map,
            sensor,
            objective,
            settings.trajectory,
            GainMethod::Direct,
            1,
        )
    } else {
        Evaluator::with_start(
            map,
            sensor,
            objective,
            settings.trajectory,
            settings.gain_method,
            start,
            settings.cmaes.threads,
        )?
    };
    let precompute_s = t0.elapsed().as_secs_f64();

    let t1 = Instant::now();
    let all: Vec<usize>;
    let counted = if settings.lattice_uses_threshold {
        evaluator.interesting_cells()
    } else {
        all = (0..map.grid.cells()).collect();
        &all
    };
    let greedy = GreedyInputs {
        grid: map.grid,
        sensor,
        cov: map.cov,
        counted,
        form: settings.objective.form,
        lambda_per_s: settings.objective.lambda_per_s,
        max_speed_mps: settings.trajectory.max_speed_mps,
        camera_rate_hz: settings.objective.camera_rate_hz,
        threads: settings.cmaes.threads,
        precision,
    };
    let count = settings.waypoints.saturating_sub(1).max(1);
    let lattice_path = greedy_search(&greedy, &settings.lattice, start, count)?;
    let lattice_evaluations = settings.lattice.len() * (lattice_path.len() - 1);
    let lattice_eval = evaluator.evaluate(&lattice_path);
    let lattice_s = t1.elapsed().as_secs_f64();

    let t2 = Instant::now();
    let sb = SearchBox::new(settings, &lattice_path, start);
    let refined = match refiner {
        Refiner::None => None,
        Refiner::Cmaes => Some(refine_cmaes(&evaluator, settings, &sb, seed)?),
        Refiner::InteriorPoint => Some(refine_interior_point(&evaluator, settings, &sb)?),
        Refiner::Bayes => Some(refine_bayes(&evaluator, settings, &sb, seed)?),
    };
    let (mut waypoints, mut evaluation, mut fallback, evaluations) = match refined {
        None => (lattice_path.clone(), lattice_eval.clone(), None, 0),
        Some((w, e, n)) => {
            let lattice = (lattice_path.as_slice(), &lattice_eval);
            let (w, e, why) = flown_result((w, e), lattice, settings.never_worse_than_lattice);
            (w, e, why, n)
        }
    };
    let optimise_s = t2.elapsed().as_secs_f64();

    if !evaluation.feasible() {
        let (w, e, why) = feasible_fallback(&evaluator, &lattice_path, start);
        waypoints = w;
        evaluation = e;
        fallback = Some(why);
    }
    let trajectory = if waypoints.len() >= 2 && waypoints.iter().any(|w| *w != start) {
        Trajectory::through(&waypoints, &settings.trajectory)?
    } else {
        hover(
            start,
            settings.objective.camera_rate_hz,
            &settings.trajectory,
        )?
    };
    Ok(Plan {
        waypoints,
        trajectory,
        evaluation,
        lattice_waypoints: lattice_path,
        lattice_evaluation: lattice_eval,
        evaluations,
        lattice_evaluations,
        precompute_s,
        lattice_s,
        optimise_s,
        fallback,
    })
}

/// The search box of the refiners: the free waypoints (all but the start) as one vector of
/// `3 (N - 1)` coordinates, each within the flight bounds.
struct SearchBox {
    start: [f64; 3],
    x0: Vec<f64>,
    lower: Vec<f64>,
    upper: Vec<f64>,
}

impl SearchBox {
    fn new(settings: &ReplanSettings, initial: &[[f64; 3]], start: [f64; 3]) -> Self {
        let free = initial.len() - 1;
        let b = &settings.objective.bounds;
        Self {
            start,
            x0: initial[1..].iter().flatten().copied().collect(),
            lower: (0..free).flat_map(|_| b.min).collect(),
            upper: (0..free).flat_map(|_| b.max).collect(),
        }
    }

    fn waypoints(&self, x: &[f64]) -> Vec<[f64; 3]> {
        std::iter::once(self.start)
            .chain(x.chunks_exact(3).map(|c| [c[0], c[1], c[2]]))
            .collect()
    }
}

/// What a refiner returns: the waypoints, their evaluation and the evaluations it spent.
type Refined = (Vec<[f64; 3]>, Evaluation, usize);

fn refine_cmaes(
    evaluator: &Evaluator<'_>,
    settings: &ReplanSettings,
    sb: &SearchBox,
    seed: u64,
) -> Result<Refined, PlanError> {
    let free = sb.x0.len() / 3;
    let sigma0: Vec<f64> = (0..free).flat_map(|_| settings.cmaes.step_m).collect();
    let options = CmaesOptions {
        lambda: Some(settings.cmaes.population),
        max_iterations: Some(settings.cmaes.max_iterations),
        lower: Some(sb.lower.clone()),
        upper: Some(sb.upper.clone()),
        seed,
        threads: settings.cmaes.threads,
        // The fixed iteration budget is the paper's stopping rule.
        tol_fun: 0.0,
        tol_x: Some(0.0),
        ..CmaesOptions::new(sb.x0.clone(), sigma0)
    };
    // An evaluation costs about M^3 for M merged rows; the rows of captures at the free waypoints
    // are a cheap stand-in for the rows of the plan's captures.
    let cost = |x: &[f64]| {
        let rows: usize = x
            .chunks_exact(3)
            .map(|p| {
                evaluator
                    .sensor
                    .capture_blocks(&evaluator.grid, p[0], p[1], p[2])
                    .len()
            })
            .sum();
        (rows as f64).powi(3)
    };
    let result = minimize_with_cost(
        |x| -evaluator.evaluate(&sb.waypoints(x)).value,
        cost,
        &options,
    )
    .map_err(optimiser_error("CMA-ES"))?;
    match settings.cmaes.result {
        CmaesResult::BestEvaluated => {
            let waypoints = sb.waypoints(&result.best.x);
            let evaluation = evaluator.evaluate(&waypoints);
            Ok((waypoints, evaluation, result.evaluations))
        }
        CmaesResult::LastGeneration => {
            // As `cmaes.m`: the final mean, projected into the box, is evaluated once more and
            // replaces the generation's best only if it scores strictly higher.
            let generation = sb.waypoints(&result.generation_best_x);
            let generation_eval = evaluator.evaluate(&generation);
            let mean = sb.waypoints(&result.mean_in_bounds);
            let mean_eval = evaluator.evaluate(&mean);
            let evaluations = result.evaluations + 1;
            if mean_eval.feasible() && mean_eval.value > generation_eval.value {
                Ok((mean, mean_eval, evaluations))
            } else {
                Ok((generation, generation_eval, evaluations))
            }
        }
    }
}

/// The interior-point baseline: minimises the negated objective over the box from the lattice
/// solution (rejected plans score `+inf`, which the method treats as failed trials) and returns
/// its best evaluated point. Deterministic: no random numbers.
fn refine_interior_point(
    evaluator: &Evaluator<'_>,
    settings: &ReplanSettings,
    sb: &SearchBox,
) -> Result<Refined, PlanError> {
    let options = InteriorPointOptions {
        max_evaluations: settings.ip.max_evaluations,
        fd_step: settings.ip.fd_step,
        ..InteriorPointOptions::new(sb.x0.clone(), sb.lower.clone(), sb.upper.clone())
    };
    let result =
        interior_point::minimize(|x| -evaluator.evaluate(&sb.waypoints(x)).value, &options)
            .map_err(optimiser_error("interior point"))?;
    let waypoints = sb.waypoints(&result.best.x);
    let evaluation = evaluator.evaluate(&waypoints);
    Ok((waypoints, evaluation, result.evaluations))
}

/// The BO baseline: time-weighted expected improvement from the lattice solution with the
/// configured cost model, then the surrogate's optimum is evaluated and kept only if it beats
/// the best evaluated point (that check is one more evaluation, counted).
fn refine_bayes(
    evaluator: &Evaluator<'_>,
    settings: &ReplanSettings,
    sb: &SearchBox,
    seed: u64,
) -> Result<Refined, PlanError> {
    let options = BayesOptOptions {
        max_evaluations: settings.bo.max_evaluations,
        initial_points: settings.bo.initial_points,
        seed,
        ..BayesOptOptions::new(sb.x0.clone(), sb.lower.clone(), sb.upper.clone())
    };
    let cost = settings.bo.cost;
    let result = bayes_opt::minimize_with_cost(
        |x| {
            let e = evaluator.evaluate(&sb.waypoints(x));
            let c = match cost {
                BoCost::Captures => e.measurements.max(1) as f64,
                BoCost::Unit => 1.0,
            };
            (-e.value, c)
        },
        &options,
    )
    .map_err(optimiser_error("Bayesian optimisation"))?;
    let best = sb.waypoints(&result.best.x);
    let best_eval = evaluator.evaluate(&best);
    let mut evaluations = result.evaluations;
    if result.surrogate_x != result.best.x {
        let candidate = sb.waypoints(&result.surrogate_x);
        let e = evaluator.evaluate(&candidate);
        evaluations += 1;
        if e.feasible() && e.value > best_eval.value {
            return Ok((candidate, e, evaluations));
        }
    }
    Ok((best, best_eval, evaluations))
}

/// What a replan flies of a refiner's `result`, given the lattice solution it started from:
/// the result, unless it cannot be flown (rejected, or NaN from a failed factorisation) or, with
/// `never_worse_than_lattice`, scores lower; then the lattice solution, with the reason. Falling
/// back costs nothing: the lattice solution was evaluated before the refiner ran.
fn flown_result(
    result: (Vec<[f64; 3]>, Evaluation),
    lattice: (&[[f64; 3]], &Evaluation),
    never_worse_than_lattice: bool,
) -> (Vec<[f64; 3]>, Evaluation, Option<String>) {
    let (w, e) = result;
    let why = if !e.feasible() || e.value.is_nan() {
        "the optimiser's result was rejected; flew the lattice path"
    } else if never_worse_than_lattice && e.value < lattice.1.value {
        "the optimiser's result scored lower; flew the lattice path"
    } else {
        return (w, e, None);
    };
    (lattice.0.to_vec(), lattice.1.clone(), Some(why.into()))
}

/// The longest feasible prefix of the lattice path, else a hover in place for one camera period.
fn feasible_fallback(
    evaluator: &Evaluator<'_>,
    lattice_path: &[[f64; 3]],
    start: [f64; 3],
) -> (Vec<[f64; 3]>, Evaluation, String) {
    for len in (2..lattice_path.len()).rev() {
        let e = evaluator.evaluate(&lattice_path[..len]);
        if e.feasible() {
            return (
                lattice_path[..len].to_vec(),
                e,
                format!("no feasible candidate; flew the first {len} lattice waypoints"),
            );
        }
    }
    let e = Evaluation {
        value: 0.0,
        gain: 0.0,
        duration_s: 1.0 / evaluator.options.camera_rate_hz,
        measurements: 1,
        rejection: None,
    };
    (
        vec![start],
        e,
        "no feasible candidate; hovering for one camera period".into(),
    )
}

/// Holding position for one camera period.
pub fn hover(
    at: [f64; 3],
    camera_rate_hz: f64,
    opts: &TrajectoryOptions,
) -> Result<Trajectory, TrajectoryError> {
    Trajectory::with_times(&[at, at], &[1.0 / camera_rate_hz], opts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lattice::build_lattice;
    use crate::objective::Bounds;
    use crate::objective::tests::{options, paper_prior_map};
    use terrain_config::Config;
    use terrain_mapping::{GaussianMap, Par, prior_map};

    fn settings(lattice: Vec<[f64; 3]>) -> ReplanSettings {
        ReplanSettings {
            waypoints: 5,
            lattice,
            objective: options(Some(0.4)),
            trajectory: TrajectoryOptions::PAPER,
            lattice_uses_threshold: false,
            never_worse_than_lattice: false,
            cmaes: CmaesSettings {
                population: 8,
                max_iterations: 6,
                step_m: [3.0, 3.0, 4.0],
                threads: 2,
                result: Default::default(),
            },
            ip: IpConfig {
                max_evaluations: 60,
                ..IpConfig::default()
            },
            bo: BoConfig {
                max_evaluations: 10,
                initial_points: 3,
                cost: BoCost::Captures,
            },
            gain_method: GainMethod::Gram,
        }
    }

    /// The paper preset's prior map (its covariance copied out) and sensor.
    struct Prior {
        map: GaussianMap,
        cov: Vec<f64>,
        sensor: SensorModel,
    }

    /// The paper start, (7.5, 7.5, 8.66) m.
    const START: [f64; 3] = [7.5, 7.5, 8.66];

    impl Prior {
        fn view(&self) -> MapView<'_> {
            MapView {
                grid: self.map.grid,
                mean: &self.map.mean,
                cov: &self.cov,
            }
        }

        /// One CMA-ES replan from the paper start.
        fn cmaes(&self, s: &ReplanSettings, seed: u64) -> Plan {
            replan(Refiner::Cmaes, s, self.view(), &self.sensor, START, seed).unwrap()
        }
    }

    /// The paper prior and the test settings with the paper lattice.
    fn paper_prior() -> (Prior, ReplanSettings) {
        let (map, cov, sensor) = paper_prior_map();
        let s = settings(Vec::new());
        let lattice = build_lattice(
            &map.grid,
            &sensor,
            &s.objective.bounds,
            &[1.0, 9.0, 17.0, 25.0],
            16,
        );
        (Prior { map, cov, sensor }, ReplanSettings { lattice, ..s })
    }

    #[test]
    fn cmaes_plan_is_feasible_and_no_worse_than_the_lattice() {
        let (prior, mut s) = paper_prior();
        s.never_worse_than_lattice = true;
        let b = s.objective.bounds;
        let p = prior.cmaes(&s, 3);
        assert!(p.evaluation.feasible(), "{:?}", p.evaluation);
        assert_eq!(p.waypoints[0], START);
        // The population's, plus the final mean's (the authors' `cmaes.m` result, the default).
        assert_eq!(p.evaluations, 8 * 6 + 1);
        if p.lattice_evaluation.feasible() {
            assert!(p.evaluation.value >= p.lattice_evaluation.value);
        }
        // Same seed, same plan, whatever the thread count.
        let mut one = s.clone();
        one.cmaes.threads = 1;
        let q = prior.cmaes(&one, 3);
        assert_eq!(p.waypoints, q.waypoints);
        // Every flown position stays inside the bounds.
        let steps = (p.trajectory.duration() / 0.05).ceil() as usize;
        for k in 0..=steps {
            let pos = p
                .trajectory
                .position((k as f64 * 0.05).min(p.trajectory.duration()));
            assert!(
                (0..3).all(|i| pos[i] >= b.min[i] - 1e-9 && pos[i] <= b.max[i] + 1e-9),
                "{pos:?}"
            );
        }
    }

    #[test]
    fn cmaes_flies_the_last_generation_or_the_best_evaluated_point_as_configured() {
        let (prior, mut s) = paper_prior();
        s.cmaes.max_iterations = 12;
        s.cmaes.result = CmaesResult::LastGeneration;
        let last = prior.cmaes(&s, 3);
        s.cmaes.result = CmaesResult::BestEvaluated;
        let best = prior.cmaes(&s, 3);
        assert_eq!(last.evaluations, best.evaluations + 1);
        // After twelve generations of eight the search has not converged: the best point came
        // from an earlier generation and scores higher than anything the last one offers.
        assert_ne!(last.waypoints, best.waypoints);
        assert!(
            best.evaluation.value > last.evaluation.value,
            "best evaluated {} vs last generation {}",
            best.evaluation.value,
            last.evaluation.value
        );
    }

    #[test]
    fn the_lattice_fallback_is_a_switch_and_off_cmaes_result_is_flown_as_returned() {
        let (prior, mut s) = paper_prior();
        // One generation of four wide steps: its best point is close to a blind guess, which the
        // greedy lattice path outscores for most seeds.
        s.cmaes.population = 4;
        s.cmaes.max_iterations = 1;
        s.cmaes.step_m = [10.0, 10.0, 10.0];
        s.never_worse_than_lattice = false;
        let (seed, flown) = (1..=20)
            .find_map(|seed| {
                let p = prior.cmaes(&s, seed);
                (p.fallback.is_none() && p.evaluation.value < p.lattice_evaluation.value)
                    .then_some((seed, p))
            })
            .expect("some seed's CMA-ES result scores below the lattice and is flown anyway");
        assert_ne!(flown.waypoints, flown.lattice_waypoints);
        assert_eq!(flown.fallback, None);
        s.never_worse_than_lattice = true;
        let kept = prior.cmaes(&s, seed);
        assert_eq!(kept.waypoints, kept.lattice_waypoints);
        assert!(
            kept.fallback
                .as_deref()
                .is_some_and(|f| f.contains("scored lower"))
        );
        assert_eq!(kept.evaluation.value, kept.lattice_evaluation.value);
        assert_eq!(kept.evaluations, flown.evaluations);
    }

    #[test]
    fn ip_and_bo_refine_the_lattice_within_their_budgets_and_repeat() {
        // The quick preset's 16 x 16 map keeps the per-replan precomputation small.
        let c =
            Config::from_toml_str(include_str!("../../../configs/quick.toml"), "quick").unwrap();
        let mut map = prior_map(&c, Par::Seq).unwrap();
        let cov = map.covariance().to_vec();
        let sensor = SensorModel::from_config(&c.sensor);
        let b = Bounds {
            min: [-8.0, -8.0, 1.0],
            max: [8.0, 8.0, 12.0],
        };
        let lattice = build_lattice(&map.grid, &sensor, &b, &[1.0, 5.0, 9.0], 9);
        let mut s = settings(lattice);
        s.objective.bounds = b;
        s.objective.camera_rate_hz = 0.5;
        s.trajectory.max_speed_mps = 4.0;
        let view = MapView {
            grid: map.grid,
            mean: &map.mean,
            cov: &cov,
        };
        let start = [2.0, 2.0, 4.0];
        for refiner in [Refiner::InteriorPoint, Refiner::Bayes] {
            let p = replan(refiner, &s, view, &sensor, start, 3).unwrap();
            assert!(p.evaluation.feasible(), "{refiner:?}: {:?}", p.evaluation);
            assert_eq!(p.waypoints[0], start);
            assert_eq!(p.waypoints.len(), s.waypoints);
            // Both improve on the lattice solution here.
            assert!(
                p.evaluation.value > p.lattice_evaluation.value,
                "{refiner:?}: {} vs lattice {}",
                p.evaluation.value,
                p.lattice_evaluation.value
            );
            match refiner {
                Refiner::InteriorPoint => {
                    assert!(p.evaluations >= 1 && p.evaluations <= s.ip.max_evaluations)
                }
                _ => assert!(
                    p.evaluations == s.bo.max_evaluations
                        || p.evaluations == s.bo.max_evaluations + 1,
                    "{}",
                    p.evaluations
                ),
            }
            // The flown polynomial is the one through the chosen waypoints.
            let again = Trajectory::through(&p.waypoints, &s.trajectory).unwrap();
            assert_eq!(again, p.trajectory);
            // Reproducible for a seed.
            let q = replan(refiner, &s, view, &sensor, start, 3).unwrap();
            assert_eq!(p.waypoints, q.waypoints, "{refiner:?}");
            assert_eq!(p.evaluations, q.evaluations);
        }
    }

    #[test]
    fn a_rejected_or_nan_result_flies_the_lattice_and_a_lower_one_only_with_the_switch() {
        let eval = |value: f64, rejected: bool| Evaluation {
            value,
            gain: 1.0,
            duration_s: 10.0,
            measurements: 2,
            rejection: rejected.then_some(crate::objective::Rejection::TooManyMeasurements(11)),
        };
        let lattice_path = [START, [0.0, 0.0, 9.0]];
        let lattice = (&lattice_path[..], &eval(1.0, false));
        let refined = vec![START, [1.0, 1.0, 9.0]];
        for switch in [false, true] {
            let fly = |e: Evaluation| flown_result((refined.clone(), e), lattice, switch);
            // Higher or equal: the result, whatever the switch.
            for v in [2.0, 1.0] {
                assert_eq!(fly(eval(v, false)), (refined.clone(), eval(v, false), None));
            }
            // Rejected or NaN: the lattice path, whatever the switch.
            for e in [eval(f64::NEG_INFINITY, true), eval(f64::NAN, false)] {
                let (w, e, why) = fly(e);
                assert_eq!((w, e), (lattice_path.to_vec(), eval(1.0, false)));
                assert!(why.unwrap().contains("rejected"));
            }
            // Lower: flown as returned (the authors), or replaced by the lattice path.
            let (w, e, why) = fly(eval(0.5, false));
            if switch {
                assert_eq!((w, e), (lattice_path.to_vec(), eval(1.0, false)));
                assert!(why.unwrap().contains("scored lower"));
            } else {
                assert_eq!((w, e, why), (refined.clone(), eval(0.5, false), None));
            }
        }
    }

    #[test]
    fn infeasible_lattice_falls_back_to_a_feasible_plan() {
        let (map, cov, sensor) = paper_prior_map();
        // Only points at the lowest altitude: interior waypoints there make the polynomial dip
        // below the bound.
        let lattice = vec![
            [-10.0, -10.0, 1.0],
            [10.0, -10.0, 1.0],
            [10.0, 10.0, 1.0],
            [-10.0, 10.0, 1.0],
        ];
        let s = settings(lattice);
        let prior = Prior { map, cov, sensor };
        let p = replan(
            Refiner::None,
            &s,
            prior.view(),
            &prior.sensor,
            [0.0, 0.0, 1.0],
            1,
        )
        .unwrap();
        assert!(p.evaluation.feasible());
        if !p.lattice_evaluation.feasible() {
            assert!(p.fallback.is_some());
            assert!(p.waypoints.len() < p.lattice_waypoints.len());
        }
    }
}
