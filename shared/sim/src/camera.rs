//! The simulated camera: block means of the ground truth plus Gaussian noise.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use terrain_config::NoiseModel;
use terrain_mapping::{Grid, Measurement, SensorModel};

/// The RNG stream a seed's camera noise is drawn from.
pub const CAMERA_STREAM: u64 = 1;

#[derive(Debug, Clone)]
pub struct Camera {
    pub sensor: SensorModel,
    pub noise_model: NoiseModel,
    rng: ChaCha8Rng,
}

impl Camera {
    pub fn new(sensor: SensorModel, noise_model: NoiseModel, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(CAMERA_STREAM);
        Self {
            sensor,
            noise_model,
            rng,
        }
    }

    /// Position in the noise stream (ChaCha word offset): what a restarted ingest restores to
    /// draw exactly the noise it would have drawn.
    pub fn rng_position(&self) -> u128 {
        self.rng.get_word_pos()
    }

    pub fn set_rng_position(&mut self, position: u128) {
        self.rng.set_word_pos(position);
    }

    /// One image from (x, y, h) as measurements: each block's mean of the truth plus noise with
    /// the filter's variance (or, under `authors-bug`, with the variance as standard deviation).
    pub fn capture(
        &mut self,
        grid: &Grid,
        truth: &[f64],
        x: f64,
        y: f64,
        altitude_m: f64,
    ) -> Vec<Measurement> {
        let variance = self.sensor.variance(altitude_m);
        let std = match self.noise_model {
            NoiseModel::Correct => variance.sqrt(),
            NoiseModel::AuthorsBug => variance,
        };
        self.sensor
            .capture_blocks(grid, x, y, altitude_m)
            .into_iter()
            .map(|block| {
                let mean =
                    block.indices(grid).map(|i| truth[i]).sum::<f64>() / block.cells() as f64;
                let e: f64 = StandardNormal.sample(&mut self.rng);
                Measurement {
                    block,
                    value: mean + std * e,
                    variance,
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use terrain_config::Config;

    fn setup(noise: NoiseModel) -> (Grid, Camera) {
        let c = Config::paper_sim();
        (
            Grid::from_config(&c.grid),
            Camera::new(SensorModel::from_config(&c.sensor), noise, 9),
        )
    }

    /// The sample variance of 40 captures of a flat field at altitude `h`, and the sensor's
    /// model variance there.
    fn noise_variance(noise: NoiseModel, h: f64) -> (f64, f64) {
        let (g, mut cam) = setup(noise);
        let truth = vec![0.5; g.cells()];
        let mut residuals = Vec::new();
        for _ in 0..40 {
            residuals.extend(
                cam.capture(&g, &truth, 0.0, 0.0, h)
                    .iter()
                    .map(|m| m.value - 0.5),
            );
        }
        let var = residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64;
        (var, cam.sensor.variance(h))
    }

    #[test]
    fn noise_has_the_model_variance() {
        let (var, want) = noise_variance(NoiseModel::Correct, 8.66);
        // 9000 samples: the sample variance is within ~3 % of the truth with high probability.
        assert!((var / want - 1.0).abs() < 0.06, "{var} vs {want}");
    }

    #[test]
    fn authors_bug_uses_variance_as_std() {
        let (var, model) = noise_variance(NoiseModel::AuthorsBug, 8.66);
        let want = model.powi(2);
        assert!((var / want - 1.0).abs() < 0.06, "{var} vs {want}");
    }

    #[test]
    fn blocks_average_the_truth() {
        let (g, mut cam) = setup(NoiseModel::Correct);
        cam.sensor.noise_a = 1e-30;
        let truth: Vec<f64> = (0..g.cells()).map(|i| i as f64).collect();
        for m in cam.capture(&g, &truth, 1.0, -2.0, 17.0) {
            let want = m.block.indices(&g).map(|i| i as f64).sum::<f64>() / m.block.cells() as f64;
            assert!((m.value - want).abs() < 1e-9);
        }
    }
}
