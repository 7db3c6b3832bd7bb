//! One image and its pose to a measurement batch: every pixel's index lands in the cell its ray
//! meets; a cell wholly in view with enough pixels is measured by their mean; measured cells
//! are grouped into the blocks of the altitude's resolution envelope as the simulated camera
//! groups its footprint, and each block has the sensor model's variance at that altitude.

use crate::geometry::{Camera, CameraPose};
use crate::index::{BandError, Bands, pixel_values};
use terrain_config::IndexConfig;
use terrain_mapping::{Block, Grid, Measurement, SensorModel};

/// What one image gave, besides its measurements.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ImageStats {
    /// Pixels whose ray met the map and whose index is defined.
    pub pixels_on_map: usize,
    /// Cells measured (wholly in view, with enough pixels).
    pub cells: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeasureError {
    #[error("image is {got_w} x {got_h} pixels, the camera's calibration {want_w} x {want_h}")]
    Size {
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error(transparent)]
    Bands(#[from] BandError),
    #[error("pose {field} = {value}: must be finite{extra}")]
    Pose {
        field: &'static str,
        value: f64,
        extra: &'static str,
    },
}

/// Turns images into measurements on one map.
#[derive(Debug, Clone)]
pub struct Measurer {
    pub camera: Camera,
    pub grid: Grid,
    pub sensor: SensorModel,
    pub index: IndexConfig,
    pub min_pixels_per_cell: usize,
}

/// Refuses a pose with a value that is not finite, or a camera at or below the ground.
pub fn check_pose(p: &CameraPose) -> Result<(), MeasureError> {
    for (field, value) in [
        ("x_m", p.x_m),
        ("y_m", p.y_m),
        ("altitude_m", p.altitude_m),
        ("yaw_deg", p.yaw_deg),
        ("roll_deg", p.roll_deg),
        ("pitch_deg", p.pitch_deg),
    ] {
        if !value.is_finite() {
            return Err(MeasureError::Pose {
                field,
                value,
                extra: "",
            });
        }
    }
    if p.altitude_m <= 0.0 {
        return Err(MeasureError::Pose {
            field: "altitude_m",
            value: p.altitude_m,
            extra: " and above the ground (> 0)",
        });
    }
    Ok(())
}

impl Measurer {
    /// The measurements of one decoded image.
    pub fn measure(
        &self,
        bands: &Bands,
        pose: &CameraPose,
    ) -> Result<(Vec<Measurement>, ImageStats), MeasureError> {
        check_pose(pose)?;
        let (w, h) = (self.camera.width(), self.camera.height());
        if (bands.width, bands.height) != (w, h) {
            return Err(MeasureError::Size {
                got_w: bands.width,
                got_h: bands.height,
                want_w: w,
                want_h: h,
            });
        }
        let values = pixel_values(&self.index, bands)?;
        let g = &self.grid;
        let mut sum = vec![0.0f64; g.cells()];
        let mut count = vec![0u32; g.cells()];
        let mut stats = ImageStats::default();
        self.camera.for_each_ground_point(pose, |i, x, y| {
            let v = values[i];
            if let Some((r, c)) = g.cell_at(x, y)
                && v.is_finite()
            {
                let k = g.index(r, c);
                sum[k] += v;
                count[k] += 1;
                stats.pixels_on_map += 1;
            }
        });
        let seen = |k: usize| {
            count[k] as usize >= self.min_pixels_per_cell && self.wholly_in_view(pose, k)
        };
        let mut measured = vec![false; g.cells()];
        let (mut r0, mut r1, mut c0, mut c1) = (usize::MAX, 0, usize::MAX, 0);
        for (k, m) in measured.iter_mut().enumerate() {
            if count[k] > 0 && seen(k) {
                *m = true;
                let (r, c) = g.row_col(k);
                (r0, r1, c0, c1) = (r0.min(r), r1.max(r), c0.min(c), c1.max(c));
            }
        }
        if r0 == usize::MAX {
            return Ok((Vec::new(), stats));
        }
        let footprint = Block {
            row: r0,
            col: c0,
            rows: r1 - r0 + 1,
            cols: c1 - c0 + 1,
        };
        let variance = self.sensor.variance(pose.altitude_m);
        let mut batch = Vec::new();
        for block in
            terrain_mapping::sensor::tile(footprint, self.sensor.downsample(pose.altitude_m))
        {
            // A block averages all its cells, so every one of them must be measured.
            if !block.indices(g).all(|k| measured[k]) {
                continue;
            }
            let mean = block
                .indices(g)
                .map(|k| sum[k] / count[k] as f64)
                .sum::<f64>()
                / block.cells() as f64;
            stats.cells += block.cells();
            batch.push(Measurement {
                block,
                value: mean,
                variance,
            });
        }
        Ok((batch, stats))
    }

    /// True when all four corners of cell `k` are in the image.
    fn wholly_in_view(&self, pose: &CameraPose, k: usize) -> bool {
        let (r, c) = self.grid.row_col(k);
        let (x, y) = self.grid.cell_centre(r, c);
        let h = 0.5 * self.grid.resolution_m;
        [(-h, -h), (h, -h), (-h, h), (h, h)]
            .iter()
            .all(|(dx, dy)| self.camera.pixel_of(pose, x + dx, y + dy).is_some())
    }
}
