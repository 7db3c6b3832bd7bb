//! Images a camera would take of a known field: every pixel shows the colour whose index is the
//! value of the cell its ray meets. Rendered and ingested through the same camera, the cells
//! come back as the field's values to within the image's quantisation; that is what the tests
//! hold image ingest to.

use crate::geometry::{Camera, CameraPose};
use image::{DynamicImage, ImageBuffer, Luma, Rgb, Rgba};
use terrain_config::{IndexConfig, IndexKind};
use terrain_mapping::Grid;

/// The brightest channel of rendered colours; the others follow from the index.
const FULL8: f64 = 255.0;
const FULL16: f64 = 65_535.0;

/// The file extension a rendered image of this index is written with: 8-bit PNG, or a 4-band
/// 16-bit TIFF for NDVI.
pub fn extension(c: &IndexConfig) -> &'static str {
    if c.kind == IndexKind::Ndvi {
        "tif"
    } else {
        "png"
    }
}

/// The 8-bit RGB colour whose index is `index` (unquantised channels).
fn colour(kind: IndexKind, index: f64) -> [f64; 3] {
    match kind {
        IndexKind::ExcessGreen => {
            // Red = blue: ExG = 2 - 6r in chromatic coordinates.
            let r = ((2.0 - index) / 6.0).clamp(0.0, 0.5);
            let g = 1.0 - 2.0 * r;
            let scale = FULL8 / g.max(r);
            [r * scale, g * scale, r * scale]
        }
        IndexKind::Saturation => {
            let s = index.clamp(0.0, 1.0);
            [FULL8 * (1.0 - s), FULL8, FULL8 * (1.0 - s)]
        }
        IndexKind::Hue => {
            let h = index.rem_euclid(360.0) / 60.0;
            let x = 1.0 - ((h % 2.0) - 1.0).abs();
            let (r, g, b) = match h as u32 {
                0 => (1.0, x, 0.0),
                1 => (x, 1.0, 0.0),
                2 => (0.0, 1.0, x),
                3 => (0.0, x, 1.0),
                4 => (x, 0.0, 1.0),
                _ => (1.0, 0.0, x),
            };
            [FULL8 * r, FULL8 * g, FULL8 * b]
        }
        IndexKind::Band => [index.clamp(0.0, FULL8); 3],
        IndexKind::Ndvi => unreachable!("NDVI is rendered as 16-bit bands"),
    }
}

/// Red and NIR of a 16-bit NDVI pixel: the larger at full scale.
fn red_nir(ndvi: f64) -> (f64, f64) {
    let n = ndvi.clamp(-1.0, 1.0);
    if n >= 0.0 {
        (FULL16 * (1.0 - n) / (1.0 + n), FULL16)
    } else {
        (FULL16, FULL16 * (1.0 + n) / (1.0 - n))
    }
}

/// The map value a rendered pixel of `value` decodes to: `value` up to the image's integer
/// quantisation (8 bits, or 16 for NDVI).
pub fn quantised_value(index: &IndexConfig, value: f64) -> f64 {
    let i = index.to_index(value);
    let samples: Vec<f32> = match index.kind {
        IndexKind::Ndvi => {
            let (red, nir) = red_nir(i);
            let mut s = vec![0.0; index.red_band.max(index.nir_band) + 1];
            s[index.red_band] = red.round() as f32;
            s[index.nir_band] = nir.round() as f32;
            s
        }
        kind => colour(kind, i)
            .map(|c| c.round().clamp(0.0, FULL8) as f32)
            .to_vec(),
    };
    let channels = if index.kind == IndexKind::Band {
        // A band renders as grey: every channel the same.
        vec![samples[0]; index.band + 1]
    } else {
        samples
    };
    index.to_value(crate::index::index_of(index, &channels))
}

/// Renders `field` (map values, one per cell of `grid`) from `pose`. Pixels off the map are
/// black.
pub fn render(
    camera: &Camera,
    grid: &Grid,
    field: &[f64],
    index: &IndexConfig,
    pose: &CameraPose,
) -> DynamicImage {
    let (w, h) = (camera.width(), camera.height());
    let mut cell_of = vec![usize::MAX; w * h];
    camera.for_each_ground_point(pose, |i, x, y| {
        if let Some((r, c)) = grid.cell_at(x, y) {
            cell_of[i] = grid.index(r, c);
        }
    });
    let q8 = |v: f64| v.round().clamp(0.0, FULL8) as u8;
    let q16 = |v: f64| v.round().clamp(0.0, FULL16) as u16;
    let (wu, hu) = (w as u32, h as u32);
    match index.kind {
        IndexKind::Ndvi => {
            let mut img = ImageBuffer::<Rgba<u16>, Vec<u16>>::new(wu, hu);
            for (i, px) in img.pixels_mut().enumerate() {
                if let Some(&v) = field.get(cell_of[i]) {
                    let (red, nir) = red_nir(index.to_index(v));
                    let mut s = [0u16; 4];
                    s[index.red_band] = q16(red);
                    s[index.nir_band] = q16(nir);
                    *px = Rgba(s);
                }
            }
            DynamicImage::ImageRgba16(img)
        }
        IndexKind::Band if index.band == 0 => {
            let mut img = ImageBuffer::<Luma<u8>, Vec<u8>>::new(wu, hu);
            for (i, px) in img.pixels_mut().enumerate() {
                if let Some(&v) = field.get(cell_of[i]) {
                    *px = Luma([q8(index.to_index(v))]);
                }
            }
            DynamicImage::ImageLuma8(img)
        }
        kind => {
            let mut img = ImageBuffer::<Rgb<u8>, Vec<u8>>::new(wu, hu);
            for (i, px) in img.pixels_mut().enumerate() {
                if let Some(&v) = field.get(cell_of[i]) {
                    *px = Rgb(colour(kind, index.to_index(v)).map(q8));
                }
            }
            DynamicImage::ImageRgb8(img)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::index_of;

    #[test]
    fn colours_have_their_index() {
        for (kind, values) in [
            (IndexKind::ExcessGreen, [-0.9, 0.0, 0.7, 1.9]),
            (IndexKind::Saturation, [0.0, 0.2, 0.5, 1.0]),
            (IndexKind::Hue, [10.0, 100.0, 200.0, 350.0]),
            (IndexKind::Band, [0.0, 17.0, 128.0, 255.0]),
        ] {
            let c = IndexConfig {
                kind,
                ..IndexConfig::default()
            };
            for v in values {
                let px = colour(kind, v).map(|s| s as f32);
                assert!((index_of(&c, &px) - v).abs() < 1e-4, "{kind:?} {v}");
            }
        }
        let c = IndexConfig {
            kind: IndexKind::Ndvi,
            ..IndexConfig::default()
        };
        for v in [-0.8, 0.0, 0.6] {
            let (red, nir) = red_nir(v);
            let px = [red as f32, 0.0, 0.0, nir as f32];
            assert!((index_of(&c, &px) - v).abs() < 1e-6, "{v}");
        }
    }
}
