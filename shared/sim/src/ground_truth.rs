//! Ground-truth fields for simulation.
//!
//! The random field follows the authors' generator (`create_continuous_map.m`): white noise on a
//! grid twice the map's size in each direction, averaged over a disk of radius r cells, of which
//! the map keeps the rows and columns r .. r + size (0-based, the authors' window), then min-max
//! normalised to [0, 1]. Our noise comes from ChaCha8 rather than MATLAB's generator, so fields are
//! statistically, not bitwise, the same as theirs.

use crate::io::{self, IoError};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use std::path::Path;
use terrain_config::{Config, GroundTruthSource};

/// A known field over the grid, row-major, with where it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    pub rows: usize,
    pub cols: usize,
    pub values: Vec<f64>,
    /// Disk radius in cells, for generated fields.
    pub cluster_radius_cells: Option<usize>,
    pub description: String,
}

/// The RNG stream of a seed's ground truth; the camera uses another stream of the same seed.
pub const GROUND_TRUTH_STREAM: u64 = 0;

/// Generates the authors' field with the given disk radius.
pub fn random_field(rows: usize, cols: usize, radius: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let (nr, nc) = (2 * rows.max(radius + 1), 2 * cols.max(radius + 1));
    let noise: Vec<f64> = (0..nr * nc).map(|_| StandardNormal.sample(rng)).collect();
    let r = radius as i64;
    let offsets: Vec<(i64, i64)> = (-r..=r)
        .flat_map(|dy| (-r..=r).map(move |dx| (dy, dx)))
        .filter(|(dy, dx)| dy * dy + dx * dx <= r * r)
        .collect();
    let mut out = Vec::with_capacity(rows * cols);
    for i in 0..rows {
        for j in 0..cols {
            let (ci, cj) = ((i + radius) as i64, (j + radius) as i64);
            let s: f64 = offsets
                .iter()
                .map(|(dy, dx)| noise[((ci + dy) as usize) * nc + (cj + dx) as usize])
                .sum();
            out.push(s / offsets.len() as f64);
        }
    }
    normalise(&mut out);
    out
}

/// Min-max normalisation to [0, 1]; a constant field becomes all 0.5.
pub fn normalise(v: &mut [f64]) {
    let lo = v.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    for x in v.iter_mut() {
        *x = if hi > lo { (*x - lo) / (hi - lo) } else { 0.5 };
    }
}

impl GroundTruth {
    /// The ground truth of trial `seed` under `config`: a generated field (radius drawn from the
    /// configured list by the seed) or the configured file.
    pub fn from_config(config: &Config, seed: u64) -> Result<Self, IoError> {
        let (rows, cols) = (config.grid.rows, config.grid.cols);
        let gt = &config.ground_truth;
        match gt.source {
            GroundTruthSource::RandomField => {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                rng.set_stream(GROUND_TRUTH_STREAM);
                let radii = &gt.cluster_radii_cells;
                let pick = rand::RngExt::random_range(&mut rng, 0..radii.len());
                let radius = radii[pick];
                Ok(Self {
                    rows,
                    cols,
                    values: random_field(rows, cols, radius, &mut rng),
                    cluster_radius_cells: Some(radius),
                    description: format!(
                        "random field, seed {seed}, cluster radius {radius} cells"
                    ),
                })
            }
            GroundTruthSource::Npy | GroundTruthSource::Png => {
                let path = gt.path.as_deref().unwrap_or(Path::new(""));
                let a = if gt.source == GroundTruthSource::Npy {
                    io::read_npy(path)?
                } else {
                    io::read_png_field(path)?
                };
                Self::loaded(path, a, rows, cols)
            }
        }
    }

    /// A `rows x cols` field from a `.npy` file (a run's or a rendered folder's
    /// `ground_truth.npy`).
    pub fn from_npy(path: &Path, rows: usize, cols: usize) -> Result<Self, IoError> {
        Self::loaded(path, io::read_npy(path)?, rows, cols)
    }

    fn loaded(path: &Path, a: io::Array2, rows: usize, cols: usize) -> Result<Self, IoError> {
        io::check_field(path, &a, rows, cols)?;
        Ok(Self {
            rows,
            cols,
            values: a.data,
            cluster_radius_cells: None,
            description: format!("loaded from {}", path.display()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_field_and_normalised() {
        let c = Config::paper_sim();
        let a = GroundTruth::from_config(&c, 3).unwrap();
        let b = GroundTruth::from_config(&c, 3).unwrap();
        assert_eq!(a, b);
        let other = GroundTruth::from_config(&c, 4).unwrap();
        assert_ne!(a.values, other.values);
        let lo = a.values.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = a.values.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        assert_eq!((lo, hi), (0.0, 1.0));
        assert!([1, 2, 3].contains(&a.cluster_radius_cells.unwrap()));
    }

    #[test]
    fn larger_radius_is_smoother() {
        // Mean absolute difference between neighbours falls as the disk grows.
        let roughness = |r: usize| {
            let mut rng = ChaCha8Rng::seed_from_u64(11);
            let f = random_field(40, 40, r, &mut rng);
            let mut s = 0.0;
            for i in 0..40 {
                for j in 0..39 {
                    s += (f[i * 40 + j + 1] - f[i * 40 + j]).abs();
                }
            }
            s
        };
        assert!(roughness(1) > roughness(2));
        assert!(roughness(2) > roughness(3));
    }

    #[test]
    fn disk_average_by_hand() {
        // Radius 1: the disk is the centre and its 4 neighbours.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut copy = rng.clone();
        let f = random_field(2, 2, 1, &mut rng);
        let (nr, nc) = (4, 4);
        let noise: Vec<f64> = (0..nr * nc)
            .map(|_| StandardNormal.sample(&mut copy))
            .collect();
        let at = |i: usize, j: usize| noise[i * nc + j];
        let mut raw: Vec<f64> = (0..2)
            .flat_map(|i| (0..2).map(move |j| (i + 1, j + 1)))
            .map(|(i, j)| {
                (at(i, j) + at(i - 1, j) + at(i + 1, j) + at(i, j - 1) + at(i, j + 1)) / 5.0
            })
            .collect();
        normalise(&mut raw);
        for (a, b) in f.iter().zip(&raw) {
            assert!((a - b).abs() < 1e-15);
        }
    }
}
