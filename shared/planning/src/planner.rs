//! One replan (Alg. 1): the greedy lattice search, then optionally CMA-ES on the waypoints.

use crate::cmaes::{CmaesError, CmaesOptions, minimize};
use crate::lattice::{GreedyInputs, greedy_search};
use crate::objective::{Evaluation, Evaluator, GainMethod, MapView, ObjectiveOptions};
use crate::trajectory::{Trajectory, TrajectoryError, TrajectoryOptions};
use std::time::Instant;
use terrain_mapping::{FusionError, Par, SensorModel};

/// The optimiser that refines the lattice solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refiner {
    /// Lattice search only.
    None,
    Cmaes,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CmaesSettings {
    pub population: usize,
    pub max_iterations: usize,
    /// Initial step per coordinate of each waypoint (x, y, altitude), metres.
    pub step_m: [f64; 3],
    /// Worker threads for the population (0: all cores).
    pub threads: usize,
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
    pub cmaes: CmaesSettings,
    pub gain_method: GainMethod,
}

#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("lattice search: {0}")]
    Fusion(#[from] FusionError),
    #[error("trajectory: {0}")]
    Trajectory(#[from] TrajectoryError),
    #[error("CMA-ES: {0}")]
    Cmaes(#[from] CmaesError),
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
    // Lattice-only scores one plan: no per-replan precomputation pays off.
    let evaluator = if refiner == Refiner::None {
        Evaluator::new(
            map,
            sensor,
            settings.objective.clone(),
            settings.trajectory,
            GainMethod::Direct,
            Par::Seq,
        )
    } else {
        Evaluator::with_start(
            map,
            sensor,
            settings.objective.clone(),
            settings.trajectory,
            settings.gain_method,
            start,
            Par::Seq,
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
        kind: settings.objective.kind,
        max_speed_mps: settings.trajectory.max_speed_mps,
        camera_rate_hz: settings.objective.camera_rate_hz,
    };
    let count = settings.waypoints.saturating_sub(1).max(1);
    let lattice_path = greedy_search(&greedy, &settings.lattice, start, count)?;
    let lattice_evaluations = settings.lattice.len() * (lattice_path.len() - 1);
    let lattice_eval = evaluator.evaluate(&lattice_path);
    let lattice_s = t1.elapsed().as_secs_f64();

    let t2 = Instant::now();
    let (mut waypoints, mut evaluation, evaluations) = match refiner {
        Refiner::None => (lattice_path.clone(), lattice_eval.clone(), 0),
        Refiner::Cmaes => {
            let (w, e, n) = refine_cmaes(&evaluator, settings, &lattice_path, start, seed)?;
            // CMA-ES starts from the lattice solution; never fly something worse than it.
            if e.value >= lattice_eval.value {
                (w, e, n)
            } else {
                (lattice_path.clone(), lattice_eval.clone(), n)
            }
        }
    };
    let optimise_s = t2.elapsed().as_secs_f64();

    let mut fallback = None;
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

fn refine_cmaes(
    evaluator: &Evaluator<'_>,
    settings: &ReplanSettings,
    initial: &[[f64; 3]],
    start: [f64; 3],
    seed: u64,
) -> Result<(Vec<[f64; 3]>, Evaluation, usize), PlanError> {
    let free = initial.len() - 1;
    let b = &settings.objective.bounds;
    let x0: Vec<f64> = initial[1..].iter().flatten().copied().collect();
    let sigma0: Vec<f64> = (0..free).flat_map(|_| settings.cmaes.step_m).collect();
    let lower: Vec<f64> = (0..free).flat_map(|_| b.min).collect();
    let upper: Vec<f64> = (0..free).flat_map(|_| b.max).collect();
    let to_waypoints = |x: &[f64]| -> Vec<[f64; 3]> {
        std::iter::once(start)
            .chain(x.chunks_exact(3).map(|c| [c[0], c[1], c[2]]))
            .collect()
    };
    let options = CmaesOptions {
        lambda: Some(settings.cmaes.population),
        max_iterations: Some(settings.cmaes.max_iterations),
        lower: Some(lower),
        upper: Some(upper),
        seed,
        threads: settings.cmaes.threads,
        // The fixed iteration budget is the paper's stopping rule.
        tol_fun: 0.0,
        tol_x: Some(0.0),
        ..CmaesOptions::new(x0, sigma0)
    };
    let result = minimize(|x| -evaluator.evaluate(&to_waypoints(x)).value, &options)?;
    let waypoints = to_waypoints(&result.best_x);
    let evaluation = evaluator.evaluate(&waypoints);
    Ok((waypoints, evaluation, result.evaluations))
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
    use crate::objective::{Bounds, ObjectiveKind};
    use terrain_config::Config;
    use terrain_mapping::prior_map;

    fn settings(lattice: Vec<[f64; 3]>) -> ReplanSettings {
        ReplanSettings {
            waypoints: 5,
            lattice,
            objective: ObjectiveOptions {
                kind: ObjectiveKind::Rate,
                threshold: Some(0.4),
                max_measurements: 10,
                camera_rate_hz: 0.15,
                bounds: Bounds {
                    min: [-15.0, -15.0, 1.0],
                    max: [15.0, 15.0, 26.0],
                },
                bounds_check_dt_s: 0.1,
                precision: crate::objective::Precision::F64,
            },
            trajectory: TrajectoryOptions::PAPER,
            lattice_uses_threshold: false,
            cmaes: CmaesSettings {
                population: 8,
                max_iterations: 6,
                step_m: [3.0, 3.0, 4.0],
                threads: 2,
            },
            gain_method: GainMethod::Gram,
        }
    }

    #[test]
    fn cmaes_plan_is_feasible_and_no_worse_than_the_lattice() {
        let c = Config::paper_sim();
        let mut map = prior_map(&c, Par::Seq).unwrap();
        let cov = map.covariance().to_vec();
        let sensor = SensorModel::from_config(&c.sensor);
        let b = Bounds {
            min: [-15.0, -15.0, 1.0],
            max: [15.0, 15.0, 26.0],
        };
        let lattice = build_lattice(&map.grid, &sensor, &b, &[1.0, 9.0, 17.0, 25.0], 16);
        let s = settings(lattice);
        let view = MapView {
            grid: map.grid,
            mean: &map.mean,
            cov: &cov,
        };
        let start = [7.5, 7.5, 8.66];
        let p = replan(Refiner::Cmaes, &s, view, &sensor, start, 3).unwrap();
        assert!(p.evaluation.feasible(), "{:?}", p.evaluation);
        assert_eq!(p.waypoints[0], start);
        assert_eq!(p.evaluations, 8 * 6);
        if p.lattice_evaluation.feasible() {
            assert!(p.evaluation.value >= p.lattice_evaluation.value);
        }
        // Same seed, same plan, whatever the thread count.
        let mut one = s.clone();
        one.cmaes.threads = 1;
        let q = replan(Refiner::Cmaes, &one, view, &sensor, start, 3).unwrap();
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
    fn infeasible_lattice_falls_back_to_a_feasible_plan() {
        let c = Config::paper_sim();
        let mut map = prior_map(&c, Par::Seq).unwrap();
        let cov = map.covariance().to_vec();
        let sensor = SensorModel::from_config(&c.sensor);
        // Only points at the lowest altitude: interior waypoints there make the polynomial dip
        // below the bound.
        let lattice = vec![
            [-10.0, -10.0, 1.0],
            [10.0, -10.0, 1.0],
            [10.0, 10.0, 1.0],
            [-10.0, 10.0, 1.0],
        ];
        let s = settings(lattice);
        let view = MapView {
            grid: map.grid,
            mean: &map.mean,
            cov: &cov,
        };
        let p = replan(Refiner::None, &s, view, &sensor, [0.0, 0.0, 1.0], 1).unwrap();
        assert!(p.evaluation.feasible());
        if !p.lattice_evaluation.feasible() {
            assert!(p.fallback.is_some());
            assert!(p.waypoints.len() < p.lattice_waypoints.len());
        }
    }
}
