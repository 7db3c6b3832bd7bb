//! The in-process mission (`terrain-ipp sim`): replan, fly the plan, capture at the camera rate,
//! fuse, repeat until the flight-time budget is spent (Section V-A). The pipeline's processes
//! run the same steps through the same library calls (`terrain_mission`, `terrain_record`).

use std::path::{Path, PathBuf};
use std::time::Instant;
use terrain_config::Config;
use terrain_mapping::metrics::{self, MapMetrics};
use terrain_mapping::{FieldMap, Par, SensorModel, field_map};
use terrain_mission::field::{local_stage, window_for};
use terrain_mission::{PlannerChoice, StepError, captures, plan_end, plan_step, replan_settings};
use terrain_planning::objective::MapView;
use terrain_planning::planner::PlanError;
use terrain_record::summary::SimExtra;
use terrain_record::{
    EvolutionPicks, ExecutorRecord, FrameEntry, FrameSnapshot, MissionOutcome, MissionRecord,
    PlanRecord, RunDir, RunLog, write_outcome,
};
use terrain_sim::camera::Camera;
use terrain_sim::ground_truth::GroundTruth;

/// The mission's error is the front end's.
pub type MissionError = crate::RunError;

/// Flies a mission in simulation; `progress` receives human-readable lines.
pub fn fly(
    config: &Config,
    planner: PlannerChoice,
    seed: u64,
    progress: &mut dyn FnMut(&str),
) -> Result<MissionOutcome, MissionError> {
    let truth = GroundTruth::from_config(config, seed)?;
    let t0 = Instant::now();
    let mut map = field_map(config, Par::Seq)?;
    let prior_build_s = t0.elapsed().as_secs_f64();
    let grid = map.grid();
    let sensor = SensorModel::from_config(&config.sensor);
    let settings = replan_settings(config, &grid, &sensor);
    let threshold = config.metrics.interesting_threshold;
    let prior_metrics = metrics::compute(map.mean(), &map.variances(), &truth.values, threshold);
    let mut camera = Camera::new(sensor.clone(), config.sensor.noise_model, seed);
    let budget = config.flight.budget_s;
    let period = 1.0 / config.flight.camera_rate_hz;
    progress(&format!(
        "{} mission, seed {seed}: {}, budget {budget} s, Tr(P0) = {:.4}",
        planner.name(),
        truth.description,
        prior_metrics.trace
    ));

    let truth_values = truth.values.clone();
    let mut record = MissionRecord::new(
        planner,
        seed,
        truth,
        prior_metrics,
        prior_build_s,
        EvolutionPicks::new(config.flight.budget_s),
        RunLog::new(),
    );
    let mut time = 0.0;
    let mut position = [
        config.flight.start_x_m,
        config.flight.start_y_m,
        config.flight.start_altitude_m,
    ];
    let mut frame: u64 = 0;
    loop {
        let index = record.plans().len();
        let t_plan = Instant::now();
        let step = match &mut map {
            FieldMap::Dense(m) => plan_step(
                config,
                planner,
                &settings,
                MapView {
                    grid,
                    mean: &m.mean.clone(),
                    cov: m.covariance(),
                },
                &sensor,
                position,
                budget - time,
                seed,
                index,
            )?,
            FieldMap::Tiled(m) => {
                // The global stage picks the window; the local stage plans on it alone.
                let w = window_for(
                    config,
                    &grid,
                    &m.mean,
                    &m.variances(),
                    settings.objective.threshold,
                    position,
                );
                let (mean, cov) = m.window((w.row, w.col), (w.rows, w.cols));
                let (wgrid, local) = local_stage(config, &grid, &sensor, &w);
                plan_step(
                    config,
                    planner,
                    &local,
                    MapView {
                        grid: wgrid,
                        mean: &mean,
                        cov: &cov,
                    },
                    &sensor,
                    position,
                    budget - time,
                    seed,
                    index,
                )?
            }
        };
        let replan_s = t_plan.elapsed().as_secs_f64();
        let duration = step.trajectory.duration();
        let last = step.last;
        let sites =
            captures(&step.trajectory, time, period, budget).map_err(|e| StepError::Plan {
                plan: index,
                source: PlanError::Trajectory(e),
            })?;

        let mut times = Vec::new();
        for &(t_abs, p) in &sites.sites {
            let batch = camera.capture(&grid, &truth_values, p[0], p[1], p[2]);
            let tf = Instant::now();
            map.fuse(&batch)
                .map_err(|source| MissionError::Fusion { t_s: t_abs, source })?;
            let fusion_s = tf.elapsed().as_secs_f64();
            let variances = map.variances();
            let m = metrics::compute(map.mean(), &variances, &truth_values, threshold);
            let snapshot = record.wants_map(t_abs).map(|_| FrameSnapshot {
                t_s: t_abs,
                mean: map.mean().to_vec(),
                variances,
            });
            record.frame(
                frame,
                &batch,
                FrameEntry {
                    t_s: t_abs,
                    pose: p,
                    metrics: m,
                    fusion_s,
                    map: snapshot,
                },
            );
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
        let end = plan_end(time, duration, budget, sites.cut);
        let plan = PlanRecord {
            index,
            t_start_s: time,
            step,
            measurement_times_s: times,
            flown_s: end.flown_s,
            time_scale: 1.0,
            refused: false,
        };
        progress(&format!(
            "plan {index}: {} waypoints, {:.1} s ({:.1} s flown), {} evaluations in {replan_s:.2} s{}",
            plan.step.waypoints.len(),
            duration,
            end.flown_s,
            plan.step.evaluations,
            plan.step
                .fallback
                .as_deref()
                .map(|f| format!(" ({f})"))
                .unwrap_or_default()
        ));
        position = plan.step.trajectory.position(end.flown_s);
        record.plan(plan, end.end_s);
        time += duration;
        // Coverage flies its one pattern; the planners replan until the budget is spent.
        if end.budget_spent || last {
            break;
        }
    }
    let end_s = time.min(budget);
    record.executor(ExecutorRecord::simulated(end_s));
    Ok(record.finish(map, end_s))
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
        let extra = SimExtra {
            mission_wall_s: t0.elapsed().as_secs_f64(),
        };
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

#[cfg(test)]
mod tests {
    use super::*;
    use terrain_config::CoverageLayout;
    use terrain_record::write::time_averaged_metrics;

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
}
