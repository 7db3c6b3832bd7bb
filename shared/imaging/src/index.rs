//! A decoded image's pixels as one index per pixel, in the map's units.

use image::DynamicImage;
use terrain_config::{IndexConfig, IndexKind};

/// A decoded image as bands of raw sample values (0..255, 0..65535, or floats as stored).
#[derive(Debug, Clone)]
pub struct Bands {
    pub width: usize,
    pub height: usize,
    pub bands: usize,
    /// Pixel-interleaved samples, row-major.
    pub samples: Vec<f32>,
}

impl Bands {
    /// Bands of raw pixels as the `images` service carries them: row-major, bands interleaved,
    /// 8-bit samples, or 16-bit little-endian ones. None unless `bits` is 8 or 16 and `bytes`
    /// holds exactly `width * height * bands` samples.
    pub fn from_raw(
        width: usize,
        height: usize,
        bands: usize,
        bits: u32,
        bytes: &[u8],
    ) -> Option<Self> {
        let count = width.checked_mul(height)?.checked_mul(bands)?;
        let samples: Vec<f32> = match bits {
            16 if bytes.len() == count.checked_mul(2)? => bytes
                .chunks_exact(2)
                .map(|b| f32::from(u16::from_le_bytes([b[0], b[1]])))
                .collect(),
            8 if bytes.len() == count => bytes.iter().map(|&b| f32::from(b)).collect(),
            _ => return None,
        };
        Some(Self {
            width,
            height,
            bands,
            samples,
        })
    }

    pub fn from_image(img: &DynamicImage) -> Self {
        fn raw<T: Copy + Into<f64>>(v: &[T]) -> Vec<f32> {
            v.iter().map(|&s| s.into() as f32).collect()
        }
        let (width, height) = (img.width() as usize, img.height() as usize);
        let (bands, samples) = match img {
            DynamicImage::ImageLuma8(i) => (1, raw(i.as_raw())),
            DynamicImage::ImageLumaA8(i) => (2, raw(i.as_raw())),
            DynamicImage::ImageRgb8(i) => (3, raw(i.as_raw())),
            DynamicImage::ImageRgba8(i) => (4, raw(i.as_raw())),
            DynamicImage::ImageLuma16(i) => (1, raw(i.as_raw())),
            DynamicImage::ImageLumaA16(i) => (2, raw(i.as_raw())),
            DynamicImage::ImageRgb16(i) => (3, raw(i.as_raw())),
            DynamicImage::ImageRgba16(i) => (4, raw(i.as_raw())),
            DynamicImage::ImageRgb32F(i) => (3, i.as_raw().clone()),
            DynamicImage::ImageRgba32F(i) => (4, i.as_raw().clone()),
            // A layout added to `image` later: its float RGBA view, scaled to 0..1.
            other => (4, other.to_rgba32f().into_raw()),
        };
        Self {
            width,
            height,
            bands,
            samples,
        }
    }
}

/// Why an image cannot give the configured index.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the {kind} index needs band {needed} (0-based), but the image has {bands} band(s)")]
pub struct BandError {
    pub kind: &'static str,
    pub needed: usize,
    pub bands: usize,
}

pub fn kind_name(kind: IndexKind) -> &'static str {
    match kind {
        IndexKind::ExcessGreen => "excess-green",
        IndexKind::Saturation => "saturation",
        IndexKind::Hue => "hue",
        IndexKind::Ndvi => "ndvi",
        IndexKind::Band => "band",
    }
}

/// The highest band an index reads.
fn needed_band(c: &IndexConfig) -> usize {
    match c.kind {
        IndexKind::ExcessGreen | IndexKind::Saturation | IndexKind::Hue => 2,
        IndexKind::Ndvi => c.red_band.max(c.nir_band),
        IndexKind::Band => c.band,
    }
}

/// Each pixel's map value (the index scaled by the config's bounds); NaN where the index is
/// undefined (a black pixel has no chromaticity, a zero red + NIR no NDVI).
pub fn pixel_values(c: &IndexConfig, b: &Bands) -> Result<Vec<f64>, BandError> {
    let needed = needed_band(c);
    if needed >= b.bands {
        return Err(BandError {
            kind: kind_name(c.kind),
            needed,
            bands: b.bands,
        });
    }
    Ok(b.samples
        .chunks_exact(b.bands)
        .map(|px| c.to_value(index_of(c, px)))
        .collect())
}

/// The raw index of one pixel's samples.
pub fn index_of(c: &IndexConfig, px: &[f32]) -> f64 {
    let s = |i: usize| px[i] as f64;
    match c.kind {
        IndexKind::ExcessGreen => {
            let (r, g, b) = (s(0), s(1), s(2));
            let sum = r + g + b;
            if sum > 0.0 {
                (2.0 * g - r - b) / sum
            } else {
                f64::NAN
            }
        }
        IndexKind::Saturation => {
            let (max, min) = max_min(s(0), s(1), s(2));
            if max > 0.0 { (max - min) / max } else { 0.0 }
        }
        IndexKind::Hue => hue_deg(s(0), s(1), s(2)),
        IndexKind::Ndvi => {
            let (red, nir) = (s(c.red_band), s(c.nir_band));
            if red + nir > 0.0 {
                (nir - red) / (nir + red)
            } else {
                f64::NAN
            }
        }
        IndexKind::Band => s(c.band),
    }
}

fn max_min(r: f64, g: f64, b: f64) -> (f64, f64) {
    (r.max(g).max(b), r.min(g).min(b))
}

/// HSV hue in [0, 360) degrees; NaN for greys, which have none.
fn hue_deg(r: f64, g: f64, b: f64) -> f64 {
    let (max, min) = max_min(r, g, b);
    let c = max - min;
    if c <= 0.0 {
        return f64::NAN;
    }
    let h = if max == r {
        ((g - b) / c).rem_euclid(6.0)
    } else if max == g {
        (b - r) / c + 2.0
    } else {
        (r - g) / c + 4.0
    };
    60.0 * h
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(kind: IndexKind) -> IndexConfig {
        IndexConfig {
            kind,
            index_range: [0.0, 1.0],
            ..IndexConfig::default()
        }
    }

    #[test]
    fn indices_of_known_colours() {
        let exg = cfg(IndexKind::ExcessGreen);
        assert_eq!(index_of(&exg, &[0.0, 255.0, 0.0]), 2.0);
        assert_eq!(index_of(&exg, &[100.0, 100.0, 100.0]), 0.0);
        assert_eq!(index_of(&exg, &[255.0, 0.0, 0.0]), -1.0);
        assert!(index_of(&exg, &[0.0, 0.0, 0.0]).is_nan());
        let sat = cfg(IndexKind::Saturation);
        assert_eq!(index_of(&sat, &[255.0, 127.5, 255.0]), 0.5);
        let hue = cfg(IndexKind::Hue);
        for (px, want) in [
            ([255.0, 0.0, 0.0], 0.0),
            ([0.0, 255.0, 0.0], 120.0),
            ([0.0, 0.0, 255.0], 240.0),
            ([255.0, 0.0, 255.0], 300.0),
            ([255.0, 255.0, 0.0], 60.0),
        ] {
            assert_eq!(index_of(&hue, &px), want, "{px:?}");
        }
        let ndvi = cfg(IndexKind::Ndvi);
        assert_eq!(index_of(&ndvi, &[1000.0, 0.0, 0.0, 3000.0]), 0.5);
    }

    #[test]
    fn bounds_scale_the_index() {
        let c = IndexConfig {
            kind: IndexKind::Band,
            index_range: [0.0, 255.0],
            value_range: [0.0, 1.0],
            band: 1,
            ..IndexConfig::default()
        };
        let b = Bands {
            width: 2,
            height: 1,
            bands: 2,
            samples: vec![9.0, 51.0, 9.0, 255.0],
        };
        assert_eq!(pixel_values(&c, &b).unwrap(), vec![0.2, 1.0]);
        assert_eq!(c.to_value(c.to_index(0.37)), 0.37);
    }

    #[test]
    fn a_missing_band_is_refused() {
        let b = Bands {
            width: 1,
            height: 1,
            bands: 1,
            samples: vec![3.0],
        };
        let e = pixel_values(&cfg(IndexKind::ExcessGreen), &b).unwrap_err();
        assert_eq!(
            e.to_string(),
            "the excess-green index needs band 2 (0-based), but the image has 1 band(s)"
        );
    }
}
