//! Writing a mission's run directory: the arrays, the CSV files, the figures and `summary.json`.

use crate::executor::{TRACKING_HEADER, executor_summary, tracking_rows};
use crate::figures::FigureError;
use crate::outcome::{MissionOutcome, PlanRecord};
use crate::rundir::{RunDir, RunDirError, RunLog};
use crate::summary::{GridSummary, MissionSummary, MissionTimings, ReplanSummary, to_json_text};
use serde::Serialize;
use terrain_config::Config;
use terrain_mapping::metrics::MapMetrics;
use terrain_mission::time_averaged_curve;
use terrain_msgs::TrackingSample;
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
pub const PLANS_HEADER: [&str; 16] = [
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
    "time_scale",
    "refused",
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
            row.push(p.time_scale.to_string());
            row.push(p.refused.to_string());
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

/// `tracking.csv`: setpoint against reported position, one row per sample.
pub fn tracking_csv(samples: &[TrackingSample]) -> Result<String, csv::Error> {
    csv_text(&TRACKING_HEADER, tracking_rows(samples))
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
    let grid = o.map.grid();
    run.write_text("config.toml", &config.to_toml_string())?;
    run.write_npy("ground_truth.npy", grid.rows, grid.cols, &o.truth.values)?;
    run.write_map(&mut o.map)?;
    let variances = o.map.variances();
    o.log.write_csvs(run)?;
    run.write_text("trajectory.csv", &trajectory_csv(&o.trajectory)?)?;
    run.write_text("plans.csv", &plans_csv(&o.plans)?)?;
    run.write_text("plan_points.csv", &plan_points_csv(&o.plans)?)?;
    if let Some(e) = o.executor.as_ref().filter(|e| !e.tracking.is_empty()) {
        run.write_text("tracking.csv", &tracking_csv(&e.tracking)?)?;
        crate::report::tracking_figure(run, &e.tracking)?;
    }
    crate::report::map_figures(
        run,
        config,
        &grid,
        &o.truth.values,
        (o.map.mean(), &variances),
        &o.log,
    )?;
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
        measurements: o.log.measurement_rows,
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
        executor: o.executor.as_ref().map(|e| {
            let slowed = o.plans.iter().filter(|p| p.time_scale > 1.0).count();
            let refused = o.plans.iter().filter(|p| p.refused).count();
            executor_summary(e, slowed, refused)
        }),
        extra,
    };
    run.write_text("summary.json", &to_json_text(&summary)?)?;
    Ok((final_metrics, averaged))
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::executor::{ExecutorRecord, FlightReport, Pause};
    use crate::outcome::MissionRecord;
    use crate::summary::{MissionSummary, SimExtra};
    use crate::testing::{TempDir, decode};
    use terrain_mapping::{FieldMap, GaussianMap, Grid};
    use terrain_mission::{PlanStep, PlannerChoice};
    use terrain_msgs::{ExecutorReport, ending, executor_kind};
    use terrain_planning::trajectory::{Trajectory, TrajectoryOptions};
    use terrain_sim::ground_truth::GroundTruth;

    const METRICS: MapMetrics = MapMetrics {
        trace: 36.0,
        trace_interesting: 10.0,
        rmse: 0.3,
        wrmse: 0.2,
        mll: 1.0,
        wmll: 0.5,
    };

    fn step(waypoints: &[[f64; 3]], time_scale: f64) -> PlanStep {
        let trajectory = Trajectory::through(waypoints, &TrajectoryOptions::PAPER).unwrap();
        PlanStep {
            waypoints: waypoints.to_vec(),
            lattice_waypoints: Vec::new(),
            trajectory: trajectory.time_scaled(time_scale),
            objective: 1.0,
            lattice_objective: 0.5,
            gain: 2.0,
            evaluations: 10,
            lattice_evaluations: 5,
            precompute_s: 0.0,
            lattice_s: 0.0,
            optimise_s: 0.0,
            fallback: None,
            last: false,
        }
    }

    /// A small mission: plan 0 flown slowed by 1.5, plan 1 refused.
    fn mission(executor: Option<ExecutorRecord>) -> (Config, MissionOutcome) {
        let mut config = Config::paper_sim();
        config.grid.rows = 6;
        config.grid.cols = 6;
        let grid = Grid::from_config(&config.grid);
        let n = grid.cells();
        let truth = GroundTruth {
            rows: 6,
            cols: 6,
            values: (0..n).map(|i| i as f64 / n as f64).collect(),
            cluster_radius_cells: None,
            description: "test field".into(),
        };
        let mut record = MissionRecord::new(
            PlannerChoice::Cmaes,
            3,
            truth,
            METRICS,
            0.1,
            crate::EvolutionPicks::new(config.flight.budget_s),
            crate::RunLog::new(),
        );
        let flown = step(&[[0.0, 0.0, 5.0], [4.0, 3.0, 6.0]], 1.5);
        let duration = flown.trajectory.duration();
        let plan = |index, t_start_s, step, flown_s, time_scale, refused| PlanRecord {
            index,
            t_start_s,
            step,
            measurement_times_s: Vec::new(),
            flown_s,
            time_scale,
            refused,
        };
        record.plan(plan(0, 0.0, flown, duration, 1.5, false), duration);
        let refused = step(&[[4.0, 3.0, 6.0], [40.0, 3.0, 6.0]], 1.0);
        record.plan(plan(1, duration, refused, 0.0, 1.0, true), duration);
        if let Some(e) = executor {
            record.executor(e);
        }
        let mut cov = vec![0.0; n * n];
        for i in 0..n {
            cov[i * n + i] = 1.0;
        }
        let map = GaussianMap::new(grid, 0.5, cov);
        (config, record.finish(FieldMap::Dense(map), duration))
    }

    fn flown_by_mavlink(samples: usize) -> ExecutorRecord {
        let tracking = (0..samples as u64)
            .map(|k| TrackingSample {
                sample: k,
                t_s: k as f64 * 0.5,
                planned: [k as f64, 0.0, 5.0],
                reported: [k as f64, 0.1 * k as f64, 5.0],
                ..TrackingSample::default()
            })
            .collect();
        ExecutorRecord {
            report: FlightReport::from(&ExecutorReport {
                kind: executor_kind::MAVLINK,
                ended: ending::PILOT,
                t_s: 12.5,
                origin_unix_ns: 1_700_000_000_000_000_000,
                crc_errors: 4,
                foreign: 2,
                ..ExecutorReport::default()
            }),
            tracking,
            pauses: vec![Pause {
                t_s: 2.0,
                cause: ending::LINK_LOST,
                paused_s: Some(3.5),
            }],
        }
    }

    fn write(name: &str, executor: Option<ExecutorRecord>) -> (TempDir, std::path::PathBuf) {
        let d = TempDir::new(name);
        let (config, mut outcome) = mission(executor);
        let run = RunDir::create(&d.file("run")).unwrap();
        let extra = SimExtra {
            mission_wall_s: 1.0,
        };
        write_outcome(&run, &config, &mut outcome, "mission", extra).unwrap();
        let out = run.finish().unwrap();
        (d, out)
    }

    fn read(path: &std::path::Path) -> String {
        std::fs::read_to_string(path).unwrap()
    }

    #[test]
    fn a_mavlink_mission_writes_tracking_and_the_executor_summary() {
        let (_d, out) = write("tracking", Some(flown_by_mavlink(5)));
        let tracking = read(&out.join("tracking.csv"));
        let lines: Vec<&str> = tracking.lines().collect();
        assert_eq!(lines[0], TRACKING_HEADER.join(","));
        assert_eq!(lines.len(), 6);
        // Sample 4: reported 0.4 m off in y.
        assert_eq!(lines[5], "2,0,4,0,5,4,0.4,5,0.4");
        let png = decode(&out.join("tracking.png"));
        assert_eq!((png.width, png.height), (1440, 560));
        assert!(png.distinct_colours() > 10);
        assert!(read(&out.join("tracking.svg")).contains("<svg"));

        let s: MissionSummary<SimExtra> =
            serde_json::from_str(&read(&out.join("summary.json"))).unwrap();
        let e = s.executor.expect("executor section");
        assert_eq!((e.kind.as_str(), e.ended.as_str()), ("mavlink", "pilot"));
        assert_eq!(e.t_end_s, 12.5);
        assert_eq!(e.origin_unix_ns, 1_700_000_000_000_000_000);
        assert_eq!(
            (e.link.crc_errors, e.link.foreign, e.link.heartbeats),
            (4, 2, 0)
        );
        let t = e.tracking.expect("tracking statistics");
        assert_eq!(t.samples, 5);
        // Errors 0, 0.1, 0.2, 0.3, 0.4 m.
        assert!((t.error_p50_m - 0.2).abs() < 1e-12, "{}", t.error_p50_m);
        assert!((t.error_p95_m - 0.38).abs() < 1e-12, "{}", t.error_p95_m);
        assert!((t.error_max_m - 0.4).abs() < 1e-12);
        assert_eq!((e.plans_slowed, e.plans_refused), (1, 1));
        assert_eq!(e.pauses.len(), 1);
        assert_eq!(e.pauses[0].cause, "link-lost");
        assert_eq!(e.pauses[0].paused_s, Some(3.5));
        assert_eq!(s.plans, 2);

        let plans = read(&out.join("plans.csv"));
        let rows: Vec<Vec<&str>> = plans.lines().map(|l| l.split(',').collect()).collect();
        assert_eq!(rows[0][14..], ["time_scale", "refused"]);
        assert_eq!(rows[1][14..], ["1.5", "false"]);
        assert_eq!(rows[2][14..], ["1", "true"]);
        assert_eq!(rows[2][3], "0", "a refused plan is not flown");
        // The refused plan adds nothing to the flown path: it ends where plan 0 does.
        let path = read(&out.join("trajectory.csv"));
        let last: Vec<f64> = path
            .lines()
            .last()
            .unwrap()
            .split(',')
            .map(|v| v.parse().unwrap())
            .collect();
        assert!((last[1] - 4.0).abs() < 0.5 && last[1] < 5.0, "{last:?}");
    }

    #[test]
    fn without_samples_there_is_no_tracking_file_nor_statistics() {
        let (_d, out) = write("no-tracking", Some(ExecutorRecord::simulated(7.0)));
        assert!(!out.join("tracking.csv").exists());
        assert!(!out.join("tracking.png").exists());
        let text = read(&out.join("summary.json"));
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let e = &v["executor"];
        assert_eq!(e["kind"], "sim");
        assert_eq!(e["ended"], "budget");
        assert_eq!(e["t_end_s"], 7.0);
        assert!(e.get("tracking").is_none(), "{e}");
        assert_eq!(e["link"]["setpoints_sent"], 0);
        assert_eq!(e["pauses"], serde_json::json!([]));
    }

    #[test]
    fn without_an_executor_record_the_summary_has_no_executor() {
        let (_d, out) = write("no-executor", None);
        let v: serde_json::Value = serde_json::from_str(&read(&out.join("summary.json"))).unwrap();
        assert!(v.get("executor").is_none());
        assert!(v.get("mission_wall_s").is_some());
    }
}
