//! The in-process mission (`terrain-ipp sim`): replan, fly the plan, capture at the camera rate,
//! fuse, repeat until the flight-time budget is spent (Section V-A). The pipeline's processes
//! run the same steps through the same library calls.

use crate::camera::Camera;
use crate::ground_truth::GroundTruth;
use crate::io::IoError;
use crate::rundir::{RunDir, RunDirError, RunLog, metrics_json};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Instant;
use terrain_config::{Config, CoverageLayout};
use terrain_mapping::metrics::{self, MapMetrics};
use terrain_mapping::{FusionError, GaussianMap, Grid, Par, PriorError, SensorModel, prior_map};
use terrain_planning::coverage::{
    CoveragePattern, cells_waypoints, coverage_trajectory, speed_for_budget,
};
use terrain_planning::lattice::build_lattice;
use terrain_planning::objective::{Bounds, GainMethod, MapView, ObjectiveOptions};
use terrain_planning::planner::{CmaesSettings, PlanError, Refiner, ReplanSettings, replan};
use terrain_planning::rigtree::{RigTreeError, RigTreeSettings, rig_tree_replan};
use terrain_planning::trajectory::{Trajectory, TrajectoryError, TrajectoryOptions};

/// Which planner flies the mission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PlannerChoice {
    /// Lattice search refined by CMA-ES (the paper's method).
    Cmaes,
    /// Lattice search only.
    Lattice,
    /// The lawnmower baseline.
    Coverage,
    /// Lattice search refined by the interior-point baseline.
    Ip,
    /// Lattice search refined by Bayesian optimisation.
    Bo,
    /// The RIG-tree baseline (replaces the lattice and the optimiser).
    RigTree,
}

impl PlannerChoice {
    pub const NAMES: &'static [&'static str] =
        &["cmaes", "lattice", "coverage", "ip", "bo", "rig-tree"];

    /// Every planner in the order of the paper's Table I.
    pub const TABLE_ORDER: [PlannerChoice; 6] = [
        PlannerChoice::Lattice,
        PlannerChoice::Cmaes,
        PlannerChoice::Ip,
        PlannerChoice::Bo,
        PlannerChoice::RigTree,
        PlannerChoice::Coverage,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PlannerChoice::Cmaes => "cmaes",
            PlannerChoice::Lattice => "lattice",
            PlannerChoice::Coverage => "coverage",
            PlannerChoice::Ip => "ip",
            PlannerChoice::Bo => "bo",
            PlannerChoice::RigTree => "rig-tree",
        }
    }

    /// The name of the paper's Table I.
    pub fn label(self) -> &'static str {
        match self {
            PlannerChoice::Cmaes => "CMA-ES",
            PlannerChoice::Lattice => "Lattice",
            PlannerChoice::Coverage => "Coverage",
            PlannerChoice::Ip => "IP",
            PlannerChoice::Bo => "BO",
            PlannerChoice::RigTree => "RIG-tree",
        }
    }

    /// The optimiser after the lattice search, for the planners that search the lattice.
    pub fn refiner(self) -> Option<Refiner> {
        match self {
            PlannerChoice::Lattice => Some(Refiner::None),
            PlannerChoice::Cmaes => Some(Refiner::Cmaes),
            PlannerChoice::Ip => Some(Refiner::InteriorPoint),
            PlannerChoice::Bo => Some(Refiner::Bayes),
            PlannerChoice::Coverage | PlannerChoice::RigTree => None,
        }
    }
}

impl FromStr for PlannerChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cmaes" => Ok(Self::Cmaes),
            "lattice" => Ok(Self::Lattice),
            "coverage" => Ok(Self::Coverage),
            "ip" => Ok(Self::Ip),
            "bo" => Ok(Self::Bo),
            "rig-tree" => Ok(Self::RigTree),
            other => Err(format!(
                "unknown planner `{other}`; expected one of: {}",
                Self::NAMES.join(", ")
            )),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum MissionError {
    #[error(transparent)]
    Io(#[from] IoError),
    #[error(transparent)]
    RunDir(#[from] RunDirError),
    #[error("figure: {0}")]
    Figure(#[from] crate::figures::FigureError),
    #[error("GP prior: {0}")]
    Prior(#[from] PriorError),
    #[error("plan {plan}: {source}")]
    Plan { plan: usize, source: PlanError },
    #[error("plan {plan}: RIG-tree: {source}")]
    RigTree { plan: usize, source: RigTreeError },
    #[error("coverage pattern: {0}")]
    Coverage(TrajectoryError),
    #[error("capture at t = {t_s} s: {source}")]
    Fusion { t_s: f64, source: FusionError },
}

/// One executed plan.
#[derive(Debug, Clone)]
pub struct PlanRecord {
    pub index: usize,
    /// Mission time at which the plan starts.
    pub t_start_s: f64,
    pub waypoints: Vec<[f64; 3]>,
    pub lattice_waypoints: Vec<[f64; 3]>,
    pub trajectory: Trajectory,
    /// Mission times of the captures taken along it.
    pub measurement_times_s: Vec<f64>,
    /// How long it was flown (shorter than its duration when the budget cut it).
    pub flown_s: f64,
    pub objective: f64,
    pub lattice_objective: f64,
    pub gain: f64,
    pub evaluations: usize,
    pub lattice_evaluations: usize,
    pub precompute_s: f64,
    pub lattice_s: f64,
    pub optimise_s: f64,
    pub fallback: Option<String>,
}

/// The map after one fused frame, for figures of the map's evolution.
#[derive(Debug, Clone)]
pub struct FrameSnapshot {
    pub t_s: f64,
    pub mean: Vec<f64>,
    pub variances: Vec<f64>,
}

/// Everything a mission produced.
pub struct MissionOutcome {
    pub planner: PlannerChoice,
    pub seed: u64,
    pub truth: GroundTruth,
    pub map: GaussianMap,
    pub prior_metrics: MapMetrics,
    pub log: RunLog,
    /// The flown path at 10 Hz: (t, position).
    pub trajectory: Vec<(f64, [f64; 3])>,
    pub plans: Vec<PlanRecord>,
    pub frames: Vec<FrameSnapshot>,
    pub prior_build_s: f64,
    pub fusion_s: Vec<f64>,
    pub mission_time_s: f64,
}

/// Samples per second of `trajectory.csv`.
pub const TRAJECTORY_HZ: f64 = 10.0;

/// The planner's settings from a config.
pub fn replan_settings(
    config: &Config,
    grid: &terrain_mapping::Grid,
    sensor: &SensorModel,
) -> ReplanSettings {
    let p = &config.planning;
    let f = &config.flight;
    let bounds = flight_bounds(config);
    ReplanSettings {
        waypoints: p.control_points,
        lattice: build_lattice(
            grid,
            sensor,
            &bounds,
            &p.lattice_altitudes_m,
            p.lattice_points_lowest,
        ),
        objective: ObjectiveOptions {
            form: p.objective,
            lambda_per_s: p.exponential_lambda_per_s,
            threshold: p
                .use_threshold
                .then_some(config.metrics.interesting_threshold),
            max_measurements: p.max_measurements,
            camera_rate_hz: f.camera_rate_hz,
            bounds,
            bounds_check_dt_s: p.bounds_check_dt_s,
            precision: p.objective_precision,
        },
        trajectory: trajectory_options(config),
        lattice_uses_threshold: p.lattice_uses_threshold,
        never_worse_than_lattice: p.never_worse_than_lattice,
        cmaes: CmaesSettings {
            population: config.cmaes.population,
            max_iterations: config.cmaes.max_iterations,
            step_m: [
                config.cmaes.step_xy_m,
                config.cmaes.step_xy_m,
                config.cmaes.step_altitude_m,
            ],
            threads: config.cmaes.threads,
            result: config.cmaes.result,
        },
        ip: config.ip.clone(),
        bo: config.bo.clone(),
        gain_method: if grid.cells() <= 4096 {
            GainMethod::Gram
        } else {
            GainMethod::Direct
        },
    }
}

/// One RIG-tree's settings from a config: its tree closes nodes beyond `remaining_budget_s` and
/// samples in the flight bounds.
pub fn rig_tree_settings(config: &Config, remaining_budget_s: f64, seed: u64) -> RigTreeSettings {
    let r = &config.rig_tree;
    RigTreeSettings {
        iterations: r.iterations,
        steer_step_m: r.steer_step_m,
        near_radius_scale_m: r.near_radius_scale_m,
        lambda_per_s: r.lambda_per_s,
        budget_s: remaining_budget_s,
        sampling_bounds: flight_bounds(config),
        expansion: r.expansion,
        max_evaluations: r.max_evaluations,
        seed,
    }
}

pub fn flight_bounds(config: &Config) -> Bounds {
    let f = &config.flight;
    Bounds {
        min: [f.x_min_m, f.y_min_m, f.altitude_min_m],
        max: [f.x_max_m, f.y_max_m, f.altitude_max_m],
    }
}

pub fn trajectory_options(config: &Config) -> TrajectoryOptions {
    let p = &config.planning;
    TrajectoryOptions {
        coeffs: p.polynomial_coeffs,
        derivative: p.minimised_derivative,
        max_speed_mps: p.max_speed_mps,
        max_accel_mps2: p.max_accel_mps2,
    }
}

/// A replan's seed: the mission seed and the plan index mixed (splitmix64), so plans differ but
/// the mission is reproducible.
pub fn plan_seed(seed: u64, plan: usize) -> u64 {
    let mut z = seed ^ (plan as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The lawnmower's waypoints in the configured layout.
pub fn coverage_waypoints(config: &Config) -> Vec<[f64; 3]> {
    let c = &config.coverage;
    let bounds = flight_bounds(config);
    match c.layout {
        CoverageLayout::Cells => cells_waypoints(
            &Grid::from_config(&config.grid),
            &SensorModel::from_config(&config.sensor),
            c.altitude_m,
            &bounds,
        ),
        CoverageLayout::Metres => {
            let mut pattern = CoveragePattern::authors(
                c.altitude_m,
                config.sensor.fov_x_deg,
                config.sensor.fov_y_deg,
            );
            if let Some(s) = c.leg_spacing_m {
                pattern.leg_spacing_m = s;
            }
            if let Some(s) = c.waypoint_spacing_m {
                pattern.waypoint_spacing_m = s;
            }
            pattern.waypoints(&bounds)
        }
    }
}

/// The coverage plan of a config: the lawnmower in the configured layout at the
/// configured speed, or at the speed that spends the budget.
pub fn coverage_plan(config: &Config) -> Result<Trajectory, TrajectoryError> {
    let waypoints = coverage_waypoints(config);
    let c = &config.coverage;
    let opts = trajectory_options(config);
    let speed = match c.speed_mps {
        Some(v) => v,
        None => speed_for_budget(
            &waypoints,
            config.flight.budget_s,
            opts.max_speed_mps,
            &opts,
        )?,
    };
    coverage_trajectory(&waypoints, speed, &opts)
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
) -> Result<PlanStep, MissionError> {
    let plan_seed = plan_seed(seed, index);
    if let Some(refiner) = planner.refiner() {
        let plan = replan(refiner, settings, map, sensor, start, plan_seed).map_err(|source| {
            MissionError::Plan {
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
            let rig = rig_tree_settings(config, remaining_budget_s, plan_seed);
            let plan = rig_tree_replan(
                map,
                sensor,
                &settings.objective,
                settings.trajectory,
                settings.gain_method,
                &rig,
                start,
            )
            .map_err(|source| MissionError::RigTree {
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
            let traj = coverage_plan(config).map_err(MissionError::Coverage)?;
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

/// Flies a mission in simulation; `progress` receives human-readable lines.
pub fn fly(
    config: &Config,
    planner: PlannerChoice,
    seed: u64,
    progress: &mut dyn FnMut(&str),
) -> Result<MissionOutcome, MissionError> {
    let truth = GroundTruth::from_config(config, seed)?;
    let t0 = Instant::now();
    let mut map = prior_map(config, Par::Seq)?;
    let prior_build_s = t0.elapsed().as_secs_f64();
    let grid = map.grid;
    let sensor = SensorModel::from_config(&config.sensor);
    let settings = replan_settings(config, &grid, &sensor);
    let threshold = config.metrics.interesting_threshold;
    let prior_metrics = metrics::compute(&map.mean, &map.variances(), &truth.values, threshold);
    let mut camera = Camera::new(sensor.clone(), config.sensor.noise_model, seed);
    let budget = config.flight.budget_s;
    let period = 1.0 / config.flight.camera_rate_hz;
    progress(&format!(
        "{} mission, seed {seed}: {}, budget {budget} s, Tr(P0) = {:.4}",
        planner.name(),
        truth.description,
        prior_metrics.trace
    ));

    let mut log = RunLog::new();
    let mut plans = Vec::new();
    let mut frames = Vec::new();
    let mut fusion_s = Vec::new();
    let mut path = Vec::new();
    let mut next_tick: u64 = 0;
    let mut time = 0.0;
    let mut position = [
        config.flight.start_x_m,
        config.flight.start_y_m,
        config.flight.start_altitude_m,
    ];
    let mut frame: u64 = 0;
    loop {
        let index = plans.len();
        let t_plan = Instant::now();
        let step = plan_step(
            config,
            planner,
            &settings,
            MapView {
                grid,
                mean: &map.mean.clone(),
                cov: map.covariance(),
            },
            &sensor,
            position,
            budget - time,
            seed,
            index,
        )?;
        let trajectory = step.trajectory;
        let replan_s = t_plan.elapsed().as_secs_f64();
        let duration = trajectory.duration();
        let sites = trajectory.sample(period).map_err(|e| MissionError::Plan {
            plan: index,
            source: PlanError::Trajectory(e),
        })?;

        let mut budget_spent = false;
        let mut times = Vec::new();
        for (t, p) in sites {
            let t_abs = time + t;
            if t_abs > budget {
                budget_spent = true;
                break;
            }
            let batch = camera.capture(&grid, &truth.values, p[0], p[1], p[2]);
            let tf = Instant::now();
            map.fuse(&batch)
                .map_err(|source| MissionError::Fusion { t_s: t_abs, source })?;
            fusion_s.push(tf.elapsed().as_secs_f64());
            let variances = map.variances();
            let m = metrics::compute(&map.mean, &variances, &truth.values, threshold);
            log.frame(frame, t_abs, (p[0], p[1], p[2]), &batch, m);
            frames.push(FrameSnapshot {
                t_s: t_abs,
                mean: map.mean.clone(),
                variances,
            });
            frame += 1;
            times.push(t_abs);
            progress(&format!(
                "t = {t_abs:6.1} s  capture {:>3} at ({:6.2}, {:6.2}, {:5.2}) m  Tr(P) = {:9.4}  RMSE = {:.4}",
                frame - 1,
                p[0],
                p[1],
                p[2],
                m.trace,
                m.rmse
            ));
        }
        let end = (time + duration).min(budget);
        if end >= time + duration {
            budget_spent |= time + duration >= budget;
        } else {
            budget_spent = true;
        }
        // The flown path on global 10 Hz ticks.
        while (next_tick as f64) / TRAJECTORY_HZ <= end + 1e-9 {
            let t_abs = next_tick as f64 / TRAJECTORY_HZ;
            path.push((t_abs, trajectory.position(t_abs - time)));
            next_tick += 1;
        }
        let flown_s = end - time;
        let record = PlanRecord {
            index,
            t_start_s: time,
            waypoints: step.waypoints,
            lattice_waypoints: step.lattice_waypoints,
            measurement_times_s: times,
            flown_s,
            objective: step.objective,
            lattice_objective: step.lattice_objective,
            gain: step.gain,
            evaluations: step.evaluations,
            lattice_evaluations: step.lattice_evaluations,
            precompute_s: step.precompute_s,
            lattice_s: step.lattice_s,
            optimise_s: step.optimise_s,
            fallback: step.fallback,
            trajectory,
        };
        progress(&format!(
            "plan {index}: {} waypoints, {:.1} s ({:.1} s flown), {} evaluations in {replan_s:.2} s{}",
            record.waypoints.len(),
            duration,
            flown_s,
            record.evaluations,
            record
                .fallback
                .as_deref()
                .map(|f| format!(" ({f})"))
                .unwrap_or_default()
        ));
        position = record.trajectory.position(flown_s);
        plans.push(record);
        time += duration;
        // Coverage flies its one pattern; the planners replan until the budget is spent.
        if budget_spent || step.last {
            break;
        }
    }
    let mission_time_s = time.min(budget);
    Ok(MissionOutcome {
        planner,
        seed,
        truth,
        map,
        prior_metrics,
        log,
        trajectory: path,
        plans,
        frames,
        prior_build_s,
        fusion_s,
        mission_time_s,
    })
}

/// Zero-order-hold time average of a metric curve on 0, dt, ..., t_end, as the paper's table
/// does (MATLAB `resample(..., 'zoh')` then `mean(..., 'omitnan')`): ticks before the first sample
/// have no value and are left out.
pub fn time_average(samples: &[(f64, f64)], t_end: f64, dt: f64) -> f64 {
    let ticks = (t_end / dt + 1e-9).floor() as usize;
    let (mut sum, mut count, mut k) = (0.0, 0usize, 0usize);
    for i in 0..=ticks {
        let t = i as f64 * dt;
        while k < samples.len() && samples[k].0 <= t + 1e-9 {
            k += 1;
        }
        if k > 0 {
            sum += samples[k - 1].1;
            count += 1;
        }
    }
    if count == 0 {
        f64::NAN
    } else {
        sum / count as f64
    }
}

/// Time averages of every metric of a run on 0:0.1:budget.
pub fn time_averaged_metrics(log: &RunLog, budget_s: f64) -> MapMetrics {
    time_averaged_curve(&log.metrics, budget_s)
}

/// Time averages of every metric of a curve (time, metrics after that frame) on 0:0.1:budget,
/// zero-order hold as [`time_average`].
pub fn time_averaged_curve(curve: &[(f64, MapMetrics)], budget_s: f64) -> MapMetrics {
    let pick = |f: fn(&MapMetrics) -> f64| -> f64 {
        let s: Vec<(f64, f64)> = curve.iter().map(|(t, m)| (*t, f(m))).collect();
        time_average(&s, budget_s, 0.1)
    };
    MapMetrics {
        trace: pick(|m| m.trace),
        trace_interesting: pick(|m| m.trace_interesting),
        rmse: pick(|m| m.rmse),
        wrmse: pick(|m| m.wrmse),
        mll: pick(|m| m.mll),
        wmll: pick(|m| m.wmll),
    }
}

fn fmt_points(points: &[[f64; 3]]) -> String {
    points
        .iter()
        .map(|p| format!("{} {} {}", p[0], p[1], p[2]))
        .collect::<Vec<_>>()
        .join(";")
}

fn fmt_list(v: &[f64]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(";")
}

/// `plans.csv`: one row per plan; list fields are `;`-separated, points as `x y z`.
pub const PLANS_HEADER: &str = "plan,t_start_s,duration_s,flown_s,objective,lattice_objective,gain,measurements,evaluations,lattice_evaluations,precompute_s,lattice_s,optimise_s,fallback,waypoints,lattice_waypoints,segment_durations_s,measurement_times_s";

pub fn plans_csv(plans: &[PlanRecord]) -> String {
    let mut s = format!("{PLANS_HEADER}\n");
    for p in plans {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            p.index,
            p.t_start_s,
            p.trajectory.duration(),
            p.flown_s,
            p.objective,
            p.lattice_objective,
            p.gain,
            p.measurement_times_s.len(),
            p.evaluations,
            p.lattice_evaluations,
            p.precompute_s,
            p.lattice_s,
            p.optimise_s,
            p.fallback.as_deref().unwrap_or("").replace(',', ";"),
            fmt_points(&p.waypoints),
            fmt_points(&p.lattice_waypoints),
            fmt_list(p.trajectory.segment_durations()),
            fmt_list(&p.measurement_times_s),
        );
    }
    s
}

pub fn trajectory_csv(path: &[(f64, [f64; 3])]) -> String {
    let mut s = String::from("t_s,x_m,y_m,altitude_m\n");
    for (t, p) in path {
        let _ = writeln!(s, "{t},{},{},{}", p[0], p[1], p[2]);
    }
    s
}

/// What `sim` reports.
pub struct SimReport {
    pub out: PathBuf,
    pub outcome: MissionOutcome,
    pub final_metrics: MapMetrics,
    pub averaged: MapMetrics,
}

/// Flies a mission and writes its run directory.
pub fn run(
    config: &Config,
    planner: PlannerChoice,
    seed: u64,
    out: &Path,
    progress: &mut dyn FnMut(&str),
) -> Result<SimReport, MissionError> {
    let run = RunDir::create(out)?;
    let t0 = Instant::now();
    let result = fly(config, planner, seed, progress).and_then(|mut outcome| {
        // Wall time of the simulated flight (planning, fusion, metrics), not of the writing.
        let extra = serde_json::json!({ "mission_wall_s": t0.elapsed().as_secs_f64() });
        let (final_metrics, averaged) = write_outcome(&run, config, &mut outcome, "sim", extra)?;
        Ok((outcome, final_metrics, averaged))
    });
    match result {
        Ok((outcome, final_metrics, averaged)) => Ok(SimReport {
            out: run.finish()?,
            outcome,
            final_metrics,
            averaged,
        }),
        Err(e) => {
            run.discard();
            Err(e)
        }
    }
}

/// Writes a mission's run directory (everything but `processes.json`); `command` names what
/// produced it in `summary.json`, whose top level also takes the keys of `extra` (an object).
/// Returns the final and time-averaged metrics.
pub fn write_outcome(
    run: &RunDir,
    config: &Config,
    o: &mut MissionOutcome,
    command: &str,
    extra: serde_json::Value,
) -> Result<(MapMetrics, MapMetrics), MissionError> {
    let grid = o.map.grid;
    let n = grid.cells();
    run.write_text("config.toml", &config.to_toml_string())?;
    run.write_npy("ground_truth.npy", grid.rows, grid.cols, &o.truth.values)?;
    run.write_npy("map_mean.npy", grid.rows, grid.cols, &o.map.mean)?;
    run.write_npy("map_cov.npy", n, n, o.map.covariance())?;
    run.write_text("measurements.csv", &o.log.measurements_csv)?;
    run.write_text("metrics.csv", &o.log.metrics_csv)?;
    run.write_text("trajectory.csv", &trajectory_csv(&o.trajectory))?;
    run.write_text("plans.csv", &plans_csv(&o.plans))?;
    crate::report::map_figures(run, config, &grid, &o.truth.values, &o.map, &o.log)?;
    crate::report::mission_figures(run, config, o)?;

    let final_metrics = o
        .log
        .metrics
        .last()
        .map(|(_, m)| *m)
        .unwrap_or(o.prior_metrics);
    let averaged = time_averaged_metrics(&o.log, config.flight.budget_s);
    let fusion_total: f64 = o.fusion_s.iter().sum();
    let replans: Vec<serde_json::Value> = o
        .plans
        .iter()
        .map(|p| {
            serde_json::json!({
                "plan": p.index,
                "t_start_s": p.t_start_s,
                "evaluations": p.evaluations,
                "lattice_evaluations": p.lattice_evaluations,
                "precompute_s": p.precompute_s,
                "lattice_s": p.lattice_s,
                "optimise_s": p.optimise_s,
                "objective": finite_or_null(p.objective),
                "lattice_objective": finite_or_null(p.lattice_objective),
                "fallback": p.fallback,
            })
        })
        .collect();
    let mut summary = serde_json::json!({
        "command": command,
        "planner": o.planner.name(),
        "seed": o.seed,
        "ground_truth": o.truth.description,
        "cluster_radius_cells": o.truth.cluster_radius_cells,
        "grid": { "rows": grid.rows, "cols": grid.cols, "resolution_m": grid.resolution_m,
                  "origin_x_m": grid.origin_x_m, "origin_y_m": grid.origin_y_m },
        "budget_s": config.flight.budget_s,
        "mission_time_s": o.mission_time_s,
        "frames": o.log.metrics.len(),
        "measurements": o.log.measurements_csv.lines().count() - 1,
        "plans": o.plans.len(),
        "prior": metrics_json(&o.prior_metrics),
        "final": metrics_json(&final_metrics),
        "time_averaged": metrics_json(&averaged),
        "timings": {
            "prior_build_s": o.prior_build_s,
            "fusion_update_s": o.fusion_s,
            "fusion_total_s": fusion_total,
            "replans": replans,
            "evaluations_total": o.plans.iter().map(|p| p.evaluations).sum::<usize>(),
        },
    });
    if let (Some(dst), serde_json::Value::Object(src)) = (summary.as_object_mut(), extra) {
        dst.extend(src);
    }
    run.write_text("summary.json", &format!("{summary:#}\n"))?;
    Ok((final_metrics, averaged))
}

fn finite_or_null(v: f64) -> serde_json::Value {
    if v.is_finite() {
        serde_json::json!(v)
    } else {
        serde_json::Value::Null
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_order_hold_average_by_hand() {
        // Samples at t = 0 (value 4) and t = 0.25 (value 2), averaged on 0:0.1:0.5:
        // ticks 0, 0.1, 0.2 hold 4; 0.3, 0.4, 0.5 hold 2 -> (3*4 + 3*2) / 6 = 3.
        let s = [(0.0, 4.0), (0.25, 2.0)];
        assert!((time_average(&s, 0.5, 0.1) - 3.0).abs() < 1e-12);
        // Ticks before the first sample are left out: first sample at 0.2 -> ticks 0.2..0.5.
        let s = [(0.2, 1.0), (0.35, 5.0)];
        // 0.2: 1, 0.3: 1, 0.4: 5, 0.5: 5 -> 3.
        assert!((time_average(&s, 0.5, 0.1) - 3.0).abs() < 1e-12);
        assert!(time_average(&[], 1.0, 0.1).is_nan());
    }

    #[test]
    fn planner_names_parse_and_bad_names_say_what_is_valid() {
        assert_eq!("cmaes".parse::<PlannerChoice>(), Ok(PlannerChoice::Cmaes));
        let e = "rrt".parse::<PlannerChoice>().unwrap_err();
        assert!(
            e.contains("`rrt`") && e.contains("cmaes, lattice, coverage, ip, bo, rig-tree"),
            "{e}"
        );
        for name in PlannerChoice::NAMES {
            let p: PlannerChoice = name.parse().unwrap();
            assert_eq!(p.name(), *name);
            assert!(PlannerChoice::TABLE_ORDER.contains(&p));
        }
    }

    /// Tr(P) does not depend on the measured values, so coverage's curve is the same for every
    /// seed and noise model: Table I's coverage row checks the layout, speed and time average.
    #[test]
    fn iros_coverage_reproduces_table_one_trace() {
        let mut config = Config::paper_sim();
        let avg = |config: &Config| {
            let outcome = fly(config, PlannerChoice::Coverage, 1, &mut |_| {}).unwrap();
            let captures = outcome.log.metrics.len();
            (time_averaged_metrics(&outcome.log, 200.0).trace, captures)
        };
        let (trace, captures) = avg(&config);
        // 31 captures: t = 0 to 200 s, the pattern's last 1.9 s cut at the budget.
        assert_eq!(captures, 31);
        assert!((trace - 165.103).abs() < 1e-3, "{trace}");
        assert!((trace - 165.121).abs() / 165.121 < 2e-4, "{trace}");
        // The later layout in metres, at the speed that spends the budget, is 6 % above it.
        config.coverage.layout = CoverageLayout::Metres;
        config.coverage.speed_mps = None;
        let (trace, _) = avg(&config);
        assert!((trace - 175.223).abs() < 1e-3, "{trace}");
    }

    #[test]
    fn plan_seeds_differ_and_repeat() {
        assert_eq!(plan_seed(1, 2), plan_seed(1, 2));
        assert_ne!(plan_seed(1, 2), plan_seed(1, 3));
        assert_ne!(plan_seed(1, 2), plan_seed(2, 2));
    }
}
