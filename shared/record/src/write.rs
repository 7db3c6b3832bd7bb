//! Writing a mission's run directory: the arrays, the CSV files, the figures and `summary.json`.

use crate::figures::FigureError;
use crate::outcome::{MissionOutcome, PlanRecord};
use crate::rundir::{RunDir, RunDirError, RunLog};
use crate::summary::{GridSummary, MissionSummary, MissionTimings, ReplanSummary, to_json_text};
use serde::Serialize;
use terrain_config::Config;
use terrain_mapping::metrics::MapMetrics;
use terrain_mission::time_averaged_curve;
use terrain_sim::io::IoError;

/// Why a run directory could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error(transparent)]
    Io(#[from] IoError),
    #[error(transparent)]
    RunDir(#[from] RunDirError),
    #[error("figure: {0}")]
    Figure(#[from] FigureError),
    #[error("CSV: {0}")]
    Csv(#[from] csv::Error),
    #[error("summary.json: {0}")]
    Json(#[from] serde_json::Error),
}

/// Time averages of every metric of a run on 0:0.1:budget.
pub fn time_averaged_metrics(log: &RunLog, budget_s: f64) -> MapMetrics {
    time_averaged_curve(&log.metrics, budget_s)
}

/// `plans.csv`: one row per plan, scalars only; the lists of each plan are in `plan_points.csv`.
pub const PLANS_HEADER: [&str; 14] = [
    "plan",
    "t_start_s",
    "duration_s",
    "flown_s",
    "objective",
    "lattice_objective",
    "gain",
    "measurements",
    "evaluations",
    "lattice_evaluations",
    "precompute_s",
    "lattice_s",
    "optimise_s",
    "fallback",
];

/// `plan_points.csv`: the plans' lists in long form, one row per element.
pub const PLAN_POINTS_HEADER: [&str; 7] = [
    "plan",
    "list",
    "index",
    "x_m",
    "y_m",
    "altitude_m",
    "value_s",
];

fn csv_text(
    header: &[&str],
    rows: impl IntoIterator<Item = Vec<String>>,
) -> Result<String, csv::Error> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(header)?;
    for row in rows {
        w.write_record(&row)?;
    }
    let bytes = w.into_inner().map_err(|e| e.into_error())?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

pub fn plans_csv(plans: &[PlanRecord]) -> Result<String, csv::Error> {
    csv_text(
        &PLANS_HEADER,
        plans.iter().map(|p| {
            let mut row = vec![p.index.to_string()];
            let times = [p.t_start_s, p.step.trajectory.duration(), p.flown_s];
            let objectives = [p.step.objective, p.step.lattice_objective, p.step.gain];
            let counts = [
                p.measurement_times_s.len(),
                p.step.evaluations,
                p.step.lattice_evaluations,
            ];
            let timings = [p.step.precompute_s, p.step.lattice_s, p.step.optimise_s];
            row.extend(times.into_iter().chain(objectives).map(|v| v.to_string()));
            row.extend(counts.map(|v| v.to_string()));
            row.extend(timings.map(|v| v.to_string()));
            row.push(p.step.fallback.clone().unwrap_or_default());
            row
        }),
    )
}

/// The lists of every plan, long form: `waypoints` and `lattice_waypoints` fill the three
/// coordinates, `segment_durations_s` and `measurement_times_s` fill `value_s`; the other cells
/// are empty.
pub fn plan_points_csv(plans: &[PlanRecord]) -> Result<String, csv::Error> {
    let mut rows = Vec::new();
    for p in plans {
        let plan = p.index.to_string();
        for (list, points) in [
            ("waypoints", &p.step.waypoints),
            ("lattice_waypoints", &p.step.lattice_waypoints),
        ] {
            for (i, q) in points.iter().enumerate() {
                rows.push(vec![
                    plan.clone(),
                    list.to_string(),
                    i.to_string(),
                    q[0].to_string(),
                    q[1].to_string(),
                    q[2].to_string(),
                    String::new(),
                ]);
            }
        }
        for (list, values) in [
            ("segment_durations_s", p.step.trajectory.segment_durations()),
            ("measurement_times_s", &p.measurement_times_s[..]),
        ] {
            for (i, v) in values.iter().enumerate() {
                rows.push(vec![
                    plan.clone(),
                    list.to_string(),
                    i.to_string(),
                    String::new(),
                    String::new(),
                    String::new(),
                    v.to_string(),
                ]);
            }
        }
    }
    csv_text(&PLAN_POINTS_HEADER, rows)
}

/// `trajectory.csv`: the flown path, `{}` formatting (the shortest text that reads back as the
/// same f64).
pub fn trajectory_csv(path: &[(f64, [f64; 3])]) -> Result<String, csv::Error> {
    csv_text(
        &["t_s", "x_m", "y_m", "altitude_m"],
        path.iter()
            .map(|(t, p)| [*t, p[0], p[1], p[2]].map(|v| v.to_string()).to_vec()),
    )
}

/// Writes a mission's run directory (everything but `processes.json`); `command` names what
/// produced it in `summary.json`, whose top level also takes the keys of `extra` (a struct or a
/// JSON object).
/// Returns the final and time-averaged metrics.
pub fn write_outcome<E: Serialize>(
    run: &RunDir,
    config: &Config,
    o: &mut MissionOutcome,
    command: &str,
    extra: E,
) -> Result<(MapMetrics, MapMetrics), RecordError> {
    let grid = o.map.grid;
    let n = grid.cells();
    run.write_text("config.toml", &config.to_toml_string())?;
    run.write_npy("ground_truth.npy", grid.rows, grid.cols, &o.truth.values)?;
    run.write_npy("map_mean.npy", grid.rows, grid.cols, &o.map.mean)?;
    run.write_npy("map_cov.npy", n, n, o.map.covariance())?;
    run.write_text("measurements.csv", &o.log.measurements_csv)?;
    run.write_text("metrics.csv", &o.log.metrics_csv)?;
    run.write_text("trajectory.csv", &trajectory_csv(&o.trajectory)?)?;
    run.write_text("plans.csv", &plans_csv(&o.plans)?)?;
    run.write_text("plan_points.csv", &plan_points_csv(&o.plans)?)?;
    crate::report::map_figures(run, config, &grid, &o.truth.values, &o.map, &o.log)?;
    crate::report::mission_figures(run, config, o)?;

    let final_metrics = o
        .log
        .metrics
        .last()
        .map(|(_, m)| *m)
        .unwrap_or(o.prior_metrics);
    let averaged = time_averaged_metrics(&o.log, config.flight.budget_s);
    let replans = o
        .plans
        .iter()
        .map(|p| ReplanSummary {
            plan: p.index,
            t_start_s: p.t_start_s,
            evaluations: p.step.evaluations,
            lattice_evaluations: p.step.lattice_evaluations,
            precompute_s: p.step.precompute_s,
            lattice_s: p.step.lattice_s,
            optimise_s: p.step.optimise_s,
            objective: finite(p.step.objective),
            lattice_objective: finite(p.step.lattice_objective),
            fallback: p.step.fallback.clone(),
        })
        .collect();
    let summary = MissionSummary {
        command: command.to_string(),
        planner: o.planner.name().to_string(),
        seed: o.seed,
        ground_truth: o.truth.description.clone(),
        cluster_radius_cells: o.truth.cluster_radius_cells,
        grid: GridSummary::from(&grid),
        budget_s: config.flight.budget_s,
        mission_time_s: o.mission_time_s,
        frames: o.log.metrics.len(),
        measurements: o.log.measurements_csv.lines().count() - 1,
        plans: o.plans.len(),
        prior: o.prior_metrics,
        final_metrics,
        time_averaged: averaged,
        timings: MissionTimings {
            prior_build_s: o.prior_build_s,
            fusion_update_s: o.fusion_s.clone(),
            fusion_total_s: o.fusion_s.iter().sum(),
            replans,
            evaluations_total: o.plans.iter().map(|p| p.step.evaluations).sum::<usize>(),
        },
        extra,
    };
    run.write_text("summary.json", &to_json_text(&summary)?)?;
    Ok((final_metrics, averaged))
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}
