//! `terrain-ipp survey`: fuse a user's own flight plan (a list of capture poses) over a simulated
//! ground truth and write the run directory.

use std::path::{Path, PathBuf};
use std::time::Instant;
use terrain_config::Config;
use terrain_mapping::{Measurement, Par, SensorModel, field_map, metrics};
use terrain_record::poses::Pose;
use terrain_record::rundir::{RunDir, RunLog};
use terrain_record::summary::{GridSummary, SurveySummary, SurveyTimings, to_json_text};
use terrain_sim::camera::Camera;
use terrain_sim::ground_truth::GroundTruth;

/// The survey's error is the front end's.
pub type SurveyError = crate::RunError;

/// What a finished survey reports.
#[derive(Debug, Clone)]
pub struct SurveyReport {
    pub out: PathBuf,
    pub frames: usize,
    pub measurements: usize,
    pub final_metrics: metrics::MapMetrics,
    pub prior_build_s: f64,
}

/// Every pose must lie within the flight bounds; checked before anything is written.
pub fn check_poses(config: &Config, poses: &[Pose], path: &Path) -> Result<(), SurveyError> {
    let f = &config.flight;
    for p in poses {
        for (field, value, lo, hi) in [
            ("x", p.x_m, f.x_min_m, f.x_max_m),
            ("y", p.y_m, f.y_min_m, f.y_max_m),
            ("altitude", p.altitude_m, f.altitude_min_m, f.altitude_max_m),
        ] {
            if !(value >= lo && value <= hi) {
                return Err(SurveyError::PoseOutOfBounds {
                    path: path.to_path_buf(),
                    line: p.line,
                    field,
                    value,
                    lo,
                    hi,
                });
            }
        }
    }
    Ok(())
}

/// One capture of a survey: when and where, and its measurements.
pub struct Frame {
    pub t_s: f64,
    pub pose: (f64, f64, f64),
    pub batch: Vec<Measurement>,
}

/// Runs a survey. Inputs are validated first; the run directory appears only when complete.
pub fn run(
    config: &Config,
    poses: &[Pose],
    poses_path: &Path,
    seed: u64,
    out: &Path,
    progress: &mut dyn FnMut(&str),
) -> Result<SurveyReport, SurveyError> {
    check_poses(config, poses, poses_path)?;
    let truth = GroundTruth::from_config(config, seed)?;
    let grid = terrain_mapping::Grid::from_config(&config.grid);
    let mut camera = Camera::new(
        SensorModel::from_config(&config.sensor),
        config.sensor.noise_model,
        seed,
    );
    let mut next = |k: usize| -> Result<Frame, SurveyError> {
        let p = &poses[k];
        Ok(Frame {
            t_s: p.t_s.unwrap_or(k as f64 / config.flight.camera_rate_hz),
            pose: (p.x_m, p.y_m, p.altitude_m),
            batch: camera.capture(&grid, &truth.values, p.x_m, p.y_m, p.altitude_m),
        })
    };
    into_run_dir(out, |run| {
        let source = Source {
            command: "survey",
            ..Source::default()
        };
        survey_into(
            config,
            &source,
            poses.len(),
            seed,
            &truth,
            run,
            progress,
            &mut next,
        )
    })
}

/// Writes a survey into a new run directory: the directory appears only when complete.
pub(crate) fn into_run_dir(
    out: &Path,
    body: impl FnOnce(&RunDir) -> Result<SurveyReport, SurveyError>,
) -> Result<SurveyReport, SurveyError> {
    let run = RunDir::create(out)?;
    match body(&run) {
        Ok(mut report) => {
            report.out = run.finish()?;
            Ok(report)
        }
        Err(e) => {
            run.discard();
            Err(e)
        }
    }
}

/// What a survey's summary says it fused.
#[derive(Debug, Clone, Default)]
pub struct Source {
    /// `survey`, or `replay`.
    pub command: &'static str,
    /// The image folder, for an image survey.
    pub images: Option<PathBuf>,
    /// Its poses file.
    pub images_poses: Option<PathBuf>,
    /// The run directory a replay re-fuses.
    pub replay_of: Option<PathBuf>,
}

/// Fuses `frames` captures from `next` into the prior and writes the run's files.
#[allow(clippy::too_many_arguments)]
pub(crate) fn survey_into(
    config: &Config,
    source: &Source,
    frames: usize,
    seed: u64,
    truth: &GroundTruth,
    run: &RunDir,
    progress: &mut dyn FnMut(&str),
    next: &mut dyn FnMut(usize) -> Result<Frame, SurveyError>,
) -> Result<SurveyReport, SurveyError> {
    let t0 = Instant::now();
    let mut map = field_map(config, Par::Seq)?;
    let prior_build_s = t0.elapsed().as_secs_f64();
    let grid = map.grid();
    let threshold = config.metrics.interesting_threshold;
    let prior_metrics = metrics::compute(map.mean(), &map.variances(), &truth.values, threshold);
    progress(&format!(
        "prior built in {prior_build_s:.2} s: {} cells, Tr(P0) = {:.4}",
        grid.cells(),
        prior_metrics.trace
    ));

    let mut log = RunLog::new();
    let mut fusion_s = Vec::with_capacity(frames);
    let mut measurements = 0;
    for k in 0..frames {
        let Frame { t_s, pose, batch } = next(k)?;
        let t = Instant::now();
        map.fuse(&batch)
            .map_err(|source| SurveyError::SurveyFusion { frame: k, source })?;
        fusion_s.push(t.elapsed().as_secs_f64());
        measurements += batch.len();
        let m = metrics::compute(map.mean(), &map.variances(), &truth.values, threshold);
        log.frame(k as u64, t_s, pose, &batch, m);
        let (x, y, h) = pose;
        progress(&format!(
            "capture {k:>3} at ({x:6.2}, {y:6.2}, {h:5.2}) m, t = {t_s:6.1} s: {:>3} measurements, Tr(P) = {:9.4}, RMSE = {:.4}",
            batch.len(),
            m.trace,
            m.rmse
        ));
    }
    let final_metrics = log.metrics.last().map(|(_, m)| *m).unwrap_or(prior_metrics);

    run.write_text("config.toml", &config.to_toml_string())?;
    run.write_npy("ground_truth.npy", grid.rows, grid.cols, &truth.values)?;
    run.write_map(&mut map)?;
    log.write_csvs(run)?;
    let variances = map.variances();
    terrain_record::report::map_figures(
        run,
        config,
        &grid,
        &truth.values,
        (map.mean(), &variances),
        &log,
    )?;

    let total: f64 = fusion_s.iter().sum();
    let summary = SurveySummary {
        command: source.command.to_string(),
        images: source.images.as_ref().map(|p| p.display().to_string()),
        images_poses: source
            .images_poses
            .as_ref()
            .map(|p| p.display().to_string()),
        replay_of: source.replay_of.as_ref().map(|p| p.display().to_string()),
        seed,
        ground_truth: truth.description.clone(),
        cluster_radius_cells: truth.cluster_radius_cells,
        grid: GridSummary::from(&grid),
        frames,
        measurements,
        prior: prior_metrics,
        final_metrics,
        timings: SurveyTimings {
            prior_build_s,
            fusion_update_s: fusion_s.clone(),
            fusion_total_s: total,
            fusion_mean_s: if fusion_s.is_empty() {
                0.0
            } else {
                total / fusion_s.len() as f64
            },
            fusion_max_s: fusion_s.iter().cloned().fold(0.0, f64::max),
        },
    };
    let text = to_json_text(&summary)?;
    run.write_text("summary.json", &text)?;
    Ok(SurveyReport {
        out: PathBuf::new(),
        frames,
        measurements,
        final_metrics,
        prior_build_s,
    })
}
