//! `terrain-ipp render` and `terrain-ipp survey --images`: images of a simulated field through
//! the configured camera, and a folder of images with poses fused into a run directory.

use std::path::{Path, PathBuf};
use terrain_config::Config;
use terrain_imaging::Measurer;
use terrain_imaging::dataset::{self, DatasetError, ImagePose, POSES_FILE};
use terrain_record::rundir::RunDir;
use terrain_sim::ground_truth::GroundTruth;

use crate::survey::{Frame, Source, SurveyError, SurveyReport, into_run_dir, survey_into};

/// The calibration `render` writes beside its images (ROS `camera_calibration` YAML).
pub const CALIBRATION_FILE: &str = "camera.yaml";
/// The field `render` images, in map units (a `rows x cols` `.npy`).
pub const TRUTH_FILE: &str = "ground_truth.npy";

/// Why an image command failed: the front end's errors, and those of the images themselves.
#[derive(Debug, thiserror::Error)]
pub enum ImageryError {
    #[error(transparent)]
    Run(#[from] SurveyError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{path} (row {line} of {poses}): {reason}")]
    Image {
        path: PathBuf,
        poses: PathBuf,
        line: usize,
        reason: String,
    },
    #[error(
        "this command needs a [camera] section in the config (intrinsics or a calibration file); see docs/IMAGERY.md"
    )]
    NoCamera,
    #[error("replay: {0}")]
    Replay(String),
}

impl From<terrain_record::RunDirError> for ImageryError {
    fn from(e: terrain_record::RunDirError) -> Self {
        Self::Run(e.into())
    }
}

impl From<terrain_sim::io::IoError> for ImageryError {
    fn from(e: terrain_sim::io::IoError) -> Self {
        Self::Run(e.into())
    }
}

fn measurer(config: &Config) -> Result<Measurer, ImageryError> {
    Measurer::from_config(config).ok_or(ImageryError::NoCamera)
}

/// What `render` wrote.
#[derive(Debug, Clone)]
pub struct RenderReport {
    pub out: PathBuf,
    pub images: usize,
}

/// Renders the seed's ground truth from every pose of `poses_path` into `out`: the images, a
/// `poses.csv` naming them, the camera's calibration and the field itself.
pub fn render(
    config: &Config,
    seed: u64,
    poses_path: &Path,
    out: &Path,
) -> Result<RenderReport, ImageryError> {
    let m = measurer(config)?;
    let rows = dataset::read_poses(poses_path)?;
    let truth = GroundTruth::from_config(config, seed)?;
    let run = RunDir::create(out)?;
    match render_into(config, &m, &rows, poses_path, seed, &truth, &run) {
        Ok(images) => Ok(RenderReport {
            out: run.finish()?,
            images,
        }),
        Err(e) => {
            run.discard();
            Err(e)
        }
    }
}

fn render_into(
    config: &Config,
    m: &Measurer,
    rows: &[ImagePose],
    poses_path: &Path,
    seed: u64,
    truth: &GroundTruth,
    run: &RunDir,
) -> Result<usize, ImageryError> {
    let ext = terrain_imaging::render::extension(&m.index);
    let mut csv = String::from("image,t_s,x_m,y_m,altitude_m,yaw_deg,roll_deg,pitch_deg\n");
    for (k, row) in rows.iter().enumerate() {
        let name = row
            .image
            .clone()
            .unwrap_or_else(|| format!("frame-{k:04}.{ext}"));
        let img =
            terrain_imaging::render::render(&m.camera, &m.grid, &truth.values, &m.index, &row.pose);
        let path = run.file(&name);
        img.save(&path).map_err(|e| ImageryError::Image {
            path: path.clone(),
            poses: poses_path.to_path_buf(),
            line: row.line,
            reason: format!("cannot write: {e}"),
        })?;
        let t_s = row.time_s(k, config.flight.camera_rate_hz);
        let p = &row.pose;
        csv.push_str(&format!(
            "{name},{t_s},{},{},{},{},{},{}\n",
            p.x_m, p.y_m, p.altitude_m, p.yaw_deg, p.roll_deg, p.pitch_deg
        ));
    }
    run.write_text(POSES_FILE, &csv)?;
    run.write_text(
        CALIBRATION_FILE,
        &terrain_config::calibration::to_ros_yaml(&m.camera.intrinsics, "terrain-ipp render"),
    )?;
    run.write_npy(TRUTH_FILE, truth.rows, truth.cols, &truth.values)?;
    run.write_text("config.toml", &config.to_toml_string())?;
    let summary = serde_json::json!({
        "command": "render",
        "seed": seed,
        "ground_truth": truth.description,
        "images": rows.len(),
        "index": terrain_imaging::index::kind_name(m.index.kind),
    });
    run.write_text("summary.json", &format!("{summary:#}\n"))
        .map_err(|e| ImageryError::Run(e.into()))?;
    Ok(rows.len())
}

/// The ground truth metrics are taken against: the folder's own (as `render` writes it), else
/// the config's at `seed`.
fn survey_truth(config: &Config, dir: &Path, seed: u64) -> Result<GroundTruth, ImageryError> {
    let path = dir.join(TRUTH_FILE);
    if !path.is_file() {
        return Ok(GroundTruth::from_config(config, seed)?);
    }
    Ok(GroundTruth::from_npy(
        &path,
        config.grid.rows,
        config.grid.cols,
    )?)
}

/// Fuses a folder of images, in the order of its poses file, into a run directory. Every row
/// and every image file is checked before anything is fused; an image that fails to decode
/// later stops the survey with nothing written.
pub fn survey(
    config: &Config,
    dir: &Path,
    poses_path: Option<&Path>,
    seed: u64,
    out: &Path,
    progress: &mut dyn FnMut(&str),
) -> Result<SurveyReport, ImageryError> {
    survey_as(
        config,
        dir,
        poses_path,
        seed,
        out,
        ("survey", None),
        progress,
    )
}

/// [`survey`], with the command and the replayed run its summary names.
pub(crate) fn survey_as(
    config: &Config,
    dir: &Path,
    poses_path: Option<&Path>,
    seed: u64,
    out: &Path,
    (command, replay_of): (&'static str, Option<&Path>),
    progress: &mut dyn FnMut(&str),
) -> Result<SurveyReport, ImageryError> {
    let m = measurer(config)?;
    let poses_path = poses_path.map_or_else(|| dir.join(POSES_FILE), Path::to_path_buf);
    let rows = dataset::read_poses(&poses_path)?;
    let files = dataset::check_images(dir, &poses_path, &rows)?;
    let truth = survey_truth(config, dir, seed)?;
    // Errors of the frame source are carried out of the survey's own error type here.
    let mut failure: Option<ImageryError> = None;
    let result = {
        let mut next = |k: usize| -> Result<Frame, SurveyError> {
            match image_frame(config, &m, &rows[k], &files[k], &poses_path, k) {
                Ok(f) => Ok(f),
                Err(e) => {
                    failure = Some(e);
                    Err(SurveyError::ImageFrame { frame: k })
                }
            }
        };
        let source = Source {
            command,
            images: Some(std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf())),
            images_poses: Some(
                std::path::absolute(&poses_path).unwrap_or_else(|_| poses_path.clone()),
            ),
            replay_of: replay_of.map(Path::to_path_buf),
        };
        into_run_dir(out, |run| {
            survey_into(
                config,
                &source,
                rows.len(),
                seed,
                &truth,
                run,
                progress,
                &mut next,
            )
        })
    };
    match (result, failure) {
        (_, Some(e)) => Err(e),
        (r, None) => Ok(r?),
    }
}

fn image_frame(
    config: &Config,
    m: &Measurer,
    row: &ImagePose,
    file: &Path,
    poses_path: &Path,
    k: usize,
) -> Result<Frame, ImageryError> {
    let bad = |reason: String| ImageryError::Image {
        path: file.to_path_buf(),
        poses: poses_path.to_path_buf(),
        line: row.line,
        reason,
    };
    let bands = dataset::decode(file).map_err(|e| match e {
        DatasetError::File { reason, .. } | DatasetError::Row { reason, .. } => bad(reason),
    })?;
    let (batch, _) = m
        .measure(&bands, &row.pose)
        .map_err(|e| bad(e.to_string()))?;
    let p = &row.pose;
    Ok(Frame {
        t_s: row.time_s(k, config.flight.camera_rate_hz),
        pose: (p.x_m, p.y_m, p.altitude_m),
        batch,
    })
}
