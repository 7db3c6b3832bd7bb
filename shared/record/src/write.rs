//! Writing a mission's run directory: the arrays, the CSV files, the figures and `summary.json`.

use crate::figures::FigureError;
use crate::outcome::{MissionOutcome, PlanRecord};
use crate::rundir::{RunDir, RunDirError, RunLog, metrics_json};
use std::fmt::Write as _;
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
}

/// Time averages of every metric of a run on 0:0.1:budget.
pub fn time_averaged_metrics(log: &RunLog, budget_s: f64) -> MapMetrics {
    time_averaged_curve(&log.metrics, budget_s)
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

/// Writes a mission's run directory (everything but `processes.json`); `command` names what
/// produced it in `summary.json`, whose top level also takes the keys of `extra` (an object).
/// Returns the final and time-averaged metrics.
pub fn write_outcome(
    run: &RunDir,
    config: &Config,
    o: &mut MissionOutcome,
    command: &str,
    extra: serde_json::Value,
) -> Result<(MapMetrics, MapMetrics), RecordError> {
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
