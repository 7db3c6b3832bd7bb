//! `[camera]`: the real camera of image ingest and rendering: pinhole intrinsics with
//! radial-tangential distortion, given inline or read from a calibration file (OpenCV or ROS
//! `camera_info` YAML), its mounting on the vehicle, and how a pixel becomes a map value.
//!
//! Loading resolves a calibration file into the inline keys, so a resolved config carries the
//! whole camera and a run directory's `config.toml` needs no other file.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

use crate::ConfigError;

/// The per-pixel index an image is turned into before it is scaled to map units.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IndexKind {
    /// Excess green 2g - r - b of the chromatic coordinates (r = R / (R + G + B), ...): in [-1, 2].
    ExcessGreen,
    /// HSV saturation, in [0, 1].
    Saturation,
    /// HSV hue, degrees in [0, 360).
    Hue,
    /// (NIR - red) / (NIR + red) of two bands of a multiband image, in [-1, 1].
    Ndvi,
    /// One band as it is (0..255 for 8-bit images, 0..65535 for 16-bit ones).
    Band,
}

/// Where the pipeline's ingest gets its measurements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraSource {
    /// The simulated camera over the ground truth (the sensor model's footprint).
    #[default]
    Simulated,
    /// Images from the `images` service (a camera driver, or the `images` executor playing a
    /// folder), measured through this camera.
    Images,
}

/// `[camera.index]`: the index and the bounds that scale it to the map's units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexConfig {
    pub kind: IndexKind,
    /// Index values mapped to `value_range[0]` and `value_range[1]` (linearly, not clamped).
    pub index_range: [f64; 2],
    /// The map values the index bounds become; the paper's maps are in [0, 1].
    #[serde(default = "unit_range")]
    pub value_range: [f64; 2],
    /// Band of `band` (0-based: R, G, B, A or NIR of a 4-band image).
    #[serde(default)]
    pub band: usize,
    /// Bands of `ndvi` (0-based).
    #[serde(default)]
    pub red_band: usize,
    #[serde(default = "default_nir")]
    pub nir_band: usize,
}

fn unit_range() -> [f64; 2] {
    [0.0, 1.0]
}

fn default_nir() -> usize {
    3
}

impl Default for IndexConfig {
    fn default() -> Self {
        Self {
            kind: IndexKind::ExcessGreen,
            index_range: [-1.0, 2.0],
            value_range: unit_range(),
            band: 0,
            red_band: 0,
            nir_band: default_nir(),
        }
    }
}

impl IndexConfig {
    /// Map value of an index value.
    pub fn to_value(&self, index: f64) -> f64 {
        let [i0, i1] = self.index_range;
        let [v0, v1] = self.value_range;
        v0 + (index - i0) / (i1 - i0) * (v1 - v0)
    }

    /// Index value of a map value (what a renderer draws).
    pub fn to_index(&self, value: f64) -> f64 {
        let [i0, i1] = self.index_range;
        let [v0, v1] = self.value_range;
        i0 + (value - v0) / (v1 - v0) * (i1 - i0)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        for (key, [a, b]) in [
            ("camera.index.index_range", self.index_range),
            ("camera.index.value_range", self.value_range),
        ] {
            if !(a.is_finite() && b.is_finite() && a != b) {
                return Err(ConfigError::invalid(
                    key,
                    format!("[{a}, {b}]"),
                    "must be two different finite numbers",
                ));
            }
        }
        for (key, band) in [
            ("camera.index.band", self.band),
            ("camera.index.red_band", self.red_band),
            ("camera.index.nir_band", self.nir_band),
        ] {
            if band > 3 {
                return Err(ConfigError::invalid(
                    key,
                    band,
                    "images carry at most 4 bands: 0 to 3",
                ));
            }
        }
        if self.kind == IndexKind::Ndvi && self.red_band == self.nir_band {
            return Err(ConfigError::invalid(
                "camera.index.nir_band",
                self.nir_band,
                "must differ from camera.index.red_band",
            ));
        }
        Ok(())
    }
}

/// `[camera]`. The intrinsics are optional only until a calibration file fills them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// OpenCV (`camera_matrix`, `distortion_coefficients`, `image_width`) or ROS `camera_info`
    /// YAML; relative paths resolve against the config file. Read at load time into the keys
    /// below, which must then be absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width_px: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height_px: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fx_px: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fy_px: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cx_px: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cy_px: Option<f64>,
    /// Radial-tangential ("plumb bob") distortion; absent: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion: Option<Distortion>,
    /// Camera-to-body rotation beyond the nadir mount (image top towards the nose): roll, pitch
    /// and yaw in degrees about the body's forward, right and down axes, applied yaw first.
    #[serde(default)]
    pub mount_rpy_deg: [f64; 3],
    /// Fewest pixels a cell's measurement averages (tmplanner's 100); cells with fewer are
    /// not measured.
    #[serde(default = "default_min_pixels")]
    pub min_pixels_per_cell: usize,
    /// What the pipeline's ingest measures: the simulated camera, or images.
    #[serde(default)]
    pub source: CameraSource,
    #[serde(default)]
    pub index: IndexConfig,
}

/// The largest camera accepted: its ray table is 8 bytes a pixel (400 MB here).
pub const MAX_PIXELS: u64 = 50_000_000;

fn default_min_pixels() -> usize {
    100
}

/// OpenCV's k1, k2, p1, p2, k3.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    #[serde(default)]
    pub k3: f64,
}

/// The resolved pinhole camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub distortion: Distortion,
}

impl Intrinsics {
    /// Full field of view along the image's x (columns) and y (rows), degrees, of the undistorted
    /// pinhole: 2 atan(w / 2 fx).
    pub fn fov_deg(&self) -> (f64, f64) {
        (
            2.0 * (self.width_px as f64 / (2.0 * self.fx_px))
                .atan()
                .to_degrees(),
            2.0 * (self.height_px as f64 / (2.0 * self.fy_px))
                .atan()
                .to_degrees(),
        )
    }
}

impl CameraConfig {
    /// Bytes of the largest image this camera's frames may carry on the wire: four bands of
    /// 16 bits.
    pub fn max_image_bytes(&self) -> u64 {
        let px = u64::from(self.width_px.unwrap_or(0)) * u64::from(self.height_px.unwrap_or(0));
        px * 4 * 2
    }

    /// The intrinsics; None before a calibration is resolved or when a key is missing
    /// ([`CameraConfig::validate`] says which).
    pub fn intrinsics(&self) -> Option<Intrinsics> {
        Some(Intrinsics {
            width_px: self.width_px?,
            height_px: self.height_px?,
            fx_px: self.fx_px?,
            fy_px: self.fy_px?,
            cx_px: self.cx_px?,
            cy_px: self.cy_px?,
            distortion: self.distortion.unwrap_or_default(),
        })
    }

    /// Reads the calibration file, if any, into the inline keys; `base` is the config's folder.
    pub fn resolve(&mut self, base: Option<&Path>) -> Result<(), ConfigError> {
        let Some(path) = self.calibration.take() else {
            return Ok(());
        };
        let path = match base {
            Some(dir) if path.is_relative() => dir.join(path),
            _ => path,
        };
        let cal = crate::calibration::read(&path)?;
        for (key, given) in [
            ("camera.width_px", self.width_px.is_some()),
            ("camera.height_px", self.height_px.is_some()),
            ("camera.fx_px", self.fx_px.is_some()),
            ("camera.fy_px", self.fy_px.is_some()),
            ("camera.cx_px", self.cx_px.is_some()),
            ("camera.cy_px", self.cy_px.is_some()),
            ("camera.distortion", self.distortion.is_some()),
        ] {
            if given {
                return Err(ConfigError::invalid(
                    key,
                    "given",
                    format!(
                        "is also in the calibration file {}: give the camera in one place",
                        path.display()
                    ),
                ));
            }
        }
        self.width_px = Some(cal.width_px);
        self.height_px = Some(cal.height_px);
        self.fx_px = Some(cal.fx_px);
        self.fy_px = Some(cal.fy_px);
        self.cx_px = Some(cal.cx_px);
        self.cy_px = Some(cal.cy_px);
        self.distortion = Some(cal.distortion);
        Ok(())
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if let Some(p) = &self.calibration {
            return Err(ConfigError::invalid(
                "camera.calibration",
                p.display(),
                "was not read (a config given as text has no folder to read it from)",
            ));
        }
        let missing = |key: &str| {
            ConfigError::invalid(
                key,
                "missing",
                "give it here or in a calibration file (camera.calibration)",
            )
        };
        let w = self.width_px.ok_or_else(|| missing("camera.width_px"))?;
        let h = self.height_px.ok_or_else(|| missing("camera.height_px"))?;
        for (key, v) in [("camera.width_px", w), ("camera.height_px", h)] {
            if v == 0 || v > 65_536 {
                return Err(ConfigError::invalid(key, v, "must be in 1..=65536 pixels"));
            }
        }
        if u64::from(w) * u64::from(h) > MAX_PIXELS {
            return Err(ConfigError::invalid(
                "camera.width_px x camera.height_px",
                format!("{w} x {h}"),
                format!(
                    "more than {} megapixels: every pixel's ray is kept in memory; downsample \
                     the images and scale the intrinsics",
                    MAX_PIXELS / 1_000_000
                ),
            ));
        }
        for (key, v) in [("camera.fx_px", self.fx_px), ("camera.fy_px", self.fy_px)] {
            let v = v.ok_or_else(|| missing(key))?;
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::invalid(
                    key,
                    v,
                    "a focal length must be a positive number of pixels",
                ));
            }
        }
        for (key, v, size) in [
            ("camera.cx_px", self.cx_px, w),
            ("camera.cy_px", self.cy_px, h),
        ] {
            let v = v.ok_or_else(|| missing(key))?;
            if !(v.is_finite() && v >= 0.0 && v <= size as f64) {
                return Err(ConfigError::invalid(
                    key,
                    v,
                    format!("the principal point must lie in the image (0..={size} pixels)"),
                ));
            }
        }
        if let Some(d) = &self.distortion {
            for (key, v) in [
                ("camera.distortion.k1", d.k1),
                ("camera.distortion.k2", d.k2),
                ("camera.distortion.p1", d.p1),
                ("camera.distortion.p2", d.p2),
                ("camera.distortion.k3", d.k3),
            ] {
                if !v.is_finite() {
                    return Err(ConfigError::invalid(key, v, "must be finite"));
                }
            }
        }
        for (i, v) in self.mount_rpy_deg.iter().enumerate() {
            if !(v.is_finite() && v.abs() <= 180.0) {
                return Err(ConfigError::invalid(
                    &format!("camera.mount_rpy_deg[{i}]"),
                    v,
                    "must be an angle in [-180, 180] degrees",
                ));
            }
        }
        if self.min_pixels_per_cell == 0 {
            return Err(ConfigError::invalid(
                "camera.min_pixels_per_cell",
                0,
                "must be at least 1",
            ));
        }
        self.index.validate()
    }
}
