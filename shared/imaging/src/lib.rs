//! Real camera images to map measurements, and rendered images of a simulated field.
//!
//! - [`geometry`]: where each pixel of the calibrated camera looks on the ground.
//! - [`index`]: a decoded image as one index per pixel (excess green, HSV, NDVI, a band).
//! - [`measure`]: an image and its pose as a measurement batch of the sensor model.
//! - [`render`]: the images a camera would take of a known field (the tests' known answers).
//! - [`dataset`]: a folder of images with its poses CSV.

pub mod dataset;
pub mod geometry;
pub mod index;
pub mod measure;
pub mod render;

pub use geometry::{Camera, CameraPose};
pub use measure::{ImageStats, MeasureError, Measurer};

impl Measurer {
    /// The measurer of a config with a `[camera]`; None without one.
    pub fn from_config(config: &terrain_config::Config) -> Option<Self> {
        let c = config.camera.as_ref()?;
        Some(Self {
            camera: Camera::from_config(c)?,
            grid: terrain_mapping::Grid::from_config(&config.grid),
            sensor: terrain_mapping::SensorModel::from_config(&config.sensor),
            index: c.index.clone(),
            min_pixels_per_cell: c.min_pixels_per_cell,
        })
    }
}
