//! `terrain-ipp replay`: a finished run's measurements (or the images of an image survey)
//! fused again under another config: another prior, another sensor model, another camera.
//!
//! Each recorded measurement keeps its block and value; its variance is the new sensor model's
//! at the frame's altitude, so a replay under the run's own config reproduces its map. From
//! images, the new camera and index measure them afresh.

use std::path::Path;
use terrain_config::Config;
use terrain_mapping::SensorModel;
use terrain_record::rundir::read_measurements;
use terrain_sim::ground_truth::GroundTruth;

use crate::imagery::ImageryError;
use crate::survey::{Frame, Source, SurveyError, SurveyReport, into_run_dir, survey_into};

// Blocks off the new map are refused by fusion's own check, naming the capture.

/// What a run directory must hold to be replayed.
fn need(run: &Path, name: &str) -> Result<std::path::PathBuf, ImageryError> {
    let p = run.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(ImageryError::Replay(format!(
            "{}: no {name}; replay reads a finished run directory of sim, mission or survey",
            run.display()
        )))
    }
}

/// The config a run was made with (its `config.toml`).
pub fn run_config(run: &Path) -> Result<Config, ImageryError> {
    Config::load(&need(run, "config.toml")?)
        .map_err(|e| ImageryError::Replay(format!("the run's own config: {e}")))
}

/// Re-fuses `run` into `out` under `config`.
pub fn replay(
    run: &Path,
    config: &Config,
    from_images: bool,
    out: &Path,
    progress: &mut dyn FnMut(&str),
) -> Result<SurveyReport, ImageryError> {
    let summary_path = need(run, "summary.json")?;
    let text = std::fs::read_to_string(&summary_path)
        .map_err(|e| ImageryError::Replay(format!("{}: {e}", summary_path.display())))?;
    let summary: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| ImageryError::Replay(format!("{}: not JSON: {e}", summary_path.display())))?;
    let seed = summary["seed"].as_u64().unwrap_or(0);
    if from_images {
        let Some(dir) = summary["images"].as_str() else {
            return Err(ImageryError::Replay(format!(
                "{}: the run was not made from images (its summary names no image folder)",
                run.display()
            )));
        };
        let poses = summary["images_poses"].as_str().map(Path::new);
        return crate::imagery::survey_as(
            config,
            Path::new(dir),
            poses,
            seed,
            out,
            ("replay", Some(run)),
            progress,
        );
    }

    let frames = read_measurements(&need(run, "measurements.csv")?)?;
    let truth_path = need(run, "ground_truth.npy")?;
    let truth = GroundTruth {
        cluster_radius_cells: summary["cluster_radius_cells"].as_u64().map(|r| r as usize),
        ..GroundTruth::from_npy(&truth_path, config.grid.rows, config.grid.cols)?
    };
    let sensor = SensorModel::from_config(&config.sensor);
    let mut next = |k: usize| -> Result<Frame, SurveyError> {
        let f = &frames[k];
        let variance = sensor.variance(f.pose.2);
        let batch = f
            .batch
            .iter()
            .map(|m| terrain_mapping::Measurement { variance, ..*m })
            .collect::<Vec<_>>();
        Ok(Frame {
            t_s: f.t_s,
            pose: f.pose,
            batch,
        })
    };
    let source = Source {
        command: "replay",
        images: None,
        images_poses: None,
        replay_of: Some(std::path::absolute(run).unwrap_or_else(|_| run.to_path_buf())),
    };
    Ok(into_run_dir(out, |dir| {
        survey_into(
            config,
            &source,
            frames.len(),
            seed,
            &truth,
            dir,
            progress,
            &mut next,
        )
    })?)
}
