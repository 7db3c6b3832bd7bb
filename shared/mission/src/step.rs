//! One plan of a mission: the call `sim` and the planner process both make.

use crate::coverage::coverage_plan;
use crate::planner_choice::PlannerChoice;
use crate::settings::{plan_seed, rig_tree_settings};
use std::time::Instant;
use terrain_config::Config;
use terrain_mapping::SensorModel;
use terrain_planning::objective::MapView;
use terrain_planning::planner::{PlanError, ReplanSettings, replan};
use terrain_planning::rigtree::{RigTreeError, rig_tree_replan};
use terrain_planning::trajectory::{Trajectory, TrajectoryError};

/// Why a plan could not be made.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    #[error("plan {plan}: {source}")]
    Plan { plan: usize, source: PlanError },
    #[error("plan {plan}: RIG-tree: {source}")]
    RigTree { plan: usize, source: RigTreeError },
    #[error("coverage pattern: {0}")]
    Coverage(TrajectoryError),
}

/// One plan of a mission and how it was found.
#[derive(Debug, Clone)]
pub struct PlanStep {
    pub waypoints: Vec<[f64; 3]>,
    /// The lattice search's path (empty for coverage and RIG-tree).
    pub lattice_waypoints: Vec<[f64; 3]>,
    pub trajectory: Trajectory,
    /// The flown plan's objective (NaN for coverage; gain * e^(-lambda T) for RIG-tree).
    pub objective: f64,
    pub lattice_objective: f64,
    pub gain: f64,
    /// Objective evaluations of the optimiser (or of the RIG-tree).
    pub evaluations: usize,
    pub lattice_evaluations: usize,
    pub precompute_s: f64,
    pub lattice_s: f64,
    /// The optimiser's (or tree's) wall time.
    pub optimise_s: f64,
    pub fallback: Option<String>,
    /// The mission ends with this plan (the coverage pattern spends the budget at once).
    pub last: bool,
}

/// Makes plan `index` of a mission from `start` on a map snapshot, with the planner's settings;
/// `remaining_budget_s` is the flight time left (the RIG-tree's horizon). `fly` and the
/// pipeline's planner process both plan through this one function.
#[allow(clippy::too_many_arguments)]
pub fn plan_step(
    config: &Config,
    planner: PlannerChoice,
    settings: &ReplanSettings,
    map: MapView<'_>,
    sensor: &SensorModel,
    start: [f64; 3],
    remaining_budget_s: f64,
    seed: u64,
    index: usize,
) -> Result<PlanStep, StepError> {
    let plan_seed = plan_seed(seed, index);
    if let Some(refiner) = planner.refiner() {
        let plan = replan(refiner, settings, map, sensor, start, plan_seed).map_err(|source| {
            StepError::Plan {
                plan: index,
                source,
            }
        })?;
        return Ok(PlanStep {
            objective: plan.evaluation.value,
            lattice_objective: plan.lattice_evaluation.value,
            gain: plan.evaluation.gain,
            evaluations: plan.evaluations,
            lattice_evaluations: plan.lattice_evaluations,
            precompute_s: plan.precompute_s,
            lattice_s: plan.lattice_s,
            optimise_s: plan.optimise_s,
            fallback: plan.fallback,
            last: false,
            waypoints: plan.waypoints,
            lattice_waypoints: plan.lattice_waypoints,
            trajectory: plan.trajectory,
        });
    }
    let t0 = Instant::now();
    match planner {
        PlannerChoice::RigTree => {
            let mut rig = rig_tree_settings(config, remaining_budget_s, plan_seed);
            // Sample where the plan may fly: the flight box, or the window of a tiled map.
            rig.sampling_bounds = settings.objective.bounds;
            let plan = rig_tree_replan(
                map,
                sensor,
                &settings.objective,
                settings.trajectory,
                settings.gain_method,
                &rig,
                start,
            )
            .map_err(|source| StepError::RigTree {
                plan: index,
                source,
            })?;
            Ok(PlanStep {
                objective: plan.evaluation.value,
                lattice_objective: f64::NAN,
                gain: plan.evaluation.gain,
                evaluations: plan.evaluations,
                lattice_evaluations: 0,
                precompute_s: plan.precompute_s,
                lattice_s: 0.0,
                optimise_s: plan.plan_s,
                fallback: plan.fallback,
                last: false,
                waypoints: plan.waypoints,
                lattice_waypoints: Vec::new(),
                trajectory: plan.trajectory,
            })
        }
        // Coverage (the lattice planners returned above).
        _ => {
            let traj = coverage_plan(config).map_err(StepError::Coverage)?;
            Ok(PlanStep {
                waypoints: vec![traj.position(0.0), traj.position(traj.duration())],
                lattice_waypoints: Vec::new(),
                trajectory: traj,
                objective: f64::NAN,
                lattice_objective: f64::NAN,
                gain: f64::NAN,
                evaluations: 0,
                lattice_evaluations: 0,
                precompute_s: 0.0,
                lattice_s: 0.0,
                optimise_s: t0.elapsed().as_secs_f64(),
                fallback: None,
                last: true,
            })
        }
    }
}
