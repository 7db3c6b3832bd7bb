//! Figures of a run directory: ground truth, map mean and map variance with the captures.

use crate::figures::{Colormap, FigureError, Hatch, MapSpec, map_png};
use crate::rundir::{RunDir, RunLog};
use terrain_config::Config;
use terrain_mapping::{GaussianMap, Grid};

/// Writes `ground_truth.png`, `map_mean.png` and `map_variance.png` (capture positions marked,
/// cells below mu_th hatched on the mean).
pub fn map_figures(
    run: &RunDir,
    config: &Config,
    grid: &Grid,
    truth: &[f64],
    map: &GaussianMap,
    log: &RunLog,
) -> Result<(), FigureError> {
    let captures: Vec<(f64, f64)> = log.captures.iter().map(|c| (c.1, c.2)).collect();
    let threshold = config.metrics.interesting_threshold;
    let biomass = |title: &str| MapSpec {
        title: title.to_string(),
        colorbar_label: "value".into(),
        colormap: Colormap::BrownGreen,
        range: Some((0.0, 1.0)),
        ..MapSpec::default()
    };
    map_png(
        &run.file("ground_truth.png"),
        grid,
        truth,
        &biomass("Ground truth"),
    )?;
    map_png(
        &run.file("map_mean.png"),
        grid,
        &map.mean,
        &MapSpec {
            points: captures.clone(),
            hatch: Some(Hatch {
                threshold,
                values: None,
            }),
            ..biomass(&format!(
                "Map mean after {} captures (hatched: < {threshold})",
                log.captures.len()
            ))
        },
    )?;
    map_png(
        &run.file("map_variance.png"),
        grid,
        &map.variances(),
        &MapSpec {
            title: format!("Map variance, Tr(P) = {:.2}", map.trace()),
            colorbar_label: "variance".into(),
            colormap: Colormap::Viridis,
            points: captures,
            ..MapSpec::default()
        },
    )?;
    Ok(())
}
