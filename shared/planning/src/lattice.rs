//! The 3-D multiresolution lattice and the greedy grid search of Alg. 1.

use crate::objective::{Bounds, batch_gain};
use terrain_config::{ObjectiveForm, Precision};
use terrain_mapping::fusion::{Workspace, predict_covariance_in_place};
use terrain_mapping::{FusionError, Grid, SensorModel};

/// Lattice levels: at each altitude a regular k x k grid of points spread over the bounds shrunk
/// by that altitude's half footprint, with point counts falling linearly from `points_at_lowest`
/// at the lowest level to 1 at the highest (the authors' `create_lattice.m`); k = floor(sqrt(count)).
pub fn build_lattice(
    grid: &Grid,
    sensor: &SensorModel,
    bounds: &Bounds,
    altitudes_m: &[f64],
    points_at_lowest: usize,
) -> Vec<[f64; 3]> {
    let (lo, hi) = altitudes_m
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &h| {
            (a.min(h), b.max(h))
        });
    let mut out = Vec::new();
    for &h in altitudes_m {
        let frac = if hi > lo { (h - lo) / (hi - lo) } else { 0.0 };
        let count = (points_at_lowest as f64 + (1.0 - points_at_lowest as f64) * frac).round();
        let k = (count.max(1.0).sqrt().floor() as usize).max(1);
        let (er, ec) = sensor.footprint_edges(h, grid.resolution_m);
        let half_x = (ec - 1) as f64 / 2.0 * grid.resolution_m;
        let half_y = (er - 1) as f64 / 2.0 * grid.resolution_m;
        let xs = spread(bounds.min[0] + half_x, bounds.max[0] - half_x, k);
        let ys = spread(bounds.min[1] + half_y, bounds.max[1] - half_y, k);
        for &x in &xs {
            for &y in &ys {
                out.push([x, y, h]);
            }
        }
    }
    out
}

/// k evenly spaced values from a to b; the midpoint when k = 1 or the interval is empty.
fn spread(a: f64, b: f64, k: usize) -> Vec<f64> {
    if k == 1 || b <= a {
        return vec![0.5 * (a + b)];
    }
    (0..k)
        .map(|i| a + (b - a) * i as f64 / (k - 1) as f64)
        .collect()
}

/// What the greedy search needs.
pub struct GreedyInputs<'a> {
    pub grid: Grid,
    pub sensor: &'a SensorModel,
    pub cov: &'a [f64],
    /// Cells whose variance the gain counts (all cells reproduces the authors' search).
    pub counted: &'a [usize],
    pub form: ObjectiveForm,
    /// lambda of [`ObjectiveForm::Exponential`].
    pub lambda_per_s: f64,
    pub max_speed_mps: f64,
    pub camera_rate_hz: f64,
    /// Worker threads scoring a round's lattice points (0: all cores); the path does not depend
    /// on it.
    pub threads: usize,
    /// Precision of the gains (the covariance and its predictions stay f64): the objective's.
    pub precision: Precision,
}

/// Alg. 1: from `start`, pick `count` lattice points one by one, each maximising gain / cost with
/// cost = max(distance / v, 1/f) (or gain e^(-lambda d / v)), then fuse a predicted measurement
/// there before choosing the next. Returns the waypoints, `start` first.
pub fn greedy_search(
    inputs: &GreedyInputs<'_>,
    lattice: &[[f64; 3]],
    start: [f64; 3],
    count: usize,
) -> Result<Vec<[f64; 3]>, FusionError> {
    let mut cov = inputs.cov.to_vec();
    let mut ws = Workspace::default();
    let mut path = vec![start];
    let mut cov32 = (inputs.precision == Precision::F32).then(|| {
        let mut c = vec![0.0f32; cov.len()];
        rounded(&mut c, &cov);
        c
    });
    let obs: Vec<Vec<(terrain_mapping::Block, f64)>> = lattice
        .iter()
        .map(|p| {
            let var = inputs.sensor.variance(p[2]);
            inputs
                .sensor
                .capture_blocks(&inputs.grid, p[0], p[1], p[2])
                .into_iter()
                .map(|b| (b, var))
                .collect()
        })
        .collect();
    for round in 0..count {
        let prev = path[path.len() - 1];
        let gains = match &cov32 {
            Some(c) => terrain_optim::parallel::map(inputs.threads, &obs, |o| {
                batch_gain(&inputs.grid, c, inputs.counted, o)
            }),
            None => terrain_optim::parallel::map(inputs.threads, &obs, |o| {
                batch_gain(&inputs.grid, &cov, inputs.counted, o)
            }),
        };
        let mut best: Option<(usize, f64)> = None;
        for (i, (p, gain)) in lattice.iter().zip(gains).enumerate() {
            let travel = dist(prev, *p) / inputs.max_speed_mps;
            let value = match inputs.form {
                ObjectiveForm::Rate => gain / travel.max(1.0 / inputs.camera_rate_hz),
                ObjectiveForm::Exponential => gain * (-inputs.lambda_per_s * travel).exp(),
            };
            // Strict comparison keeps the first of equal candidates, as the authors' loop does.
            if value.is_finite() && best.is_none_or(|(_, b)| value > b) {
                best = Some((i, value));
            }
        }
        let Some((i, _)) = best else { break };
        // The last choice needs no prediction after it.
        if round + 1 < count {
            predict_covariance_in_place(&inputs.grid, &mut cov, &obs[i], &mut ws, 1)?;
            if let Some(c) = &mut cov32 {
                rounded(c, &cov);
            }
        }
        path.push(lattice[i]);
    }
    Ok(path)
}

fn rounded(dst: &mut [f32], src: &[f64]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = *s as f32;
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use terrain_config::Config;
    use terrain_mapping::prior_map;

    fn paper() -> (Grid, SensorModel, Bounds) {
        let c = Config::paper_sim();
        (
            Grid::from_config(&c.grid),
            SensorModel::from_config(&c.sensor),
            Bounds {
                min: [-15.0, -15.0, 1.0],
                max: [15.0, 15.0, 26.0],
            },
        )
    }

    #[test]
    fn paper_lattice_has_30_points_on_4_levels() {
        let (g, s, b) = paper();
        let l = build_lattice(&g, &s, &b, &[1.0, 9.0, 17.0, 25.0], 16);
        assert_eq!(l.len(), 30);
        let count = |h: f64| l.iter().filter(|p| p[2] == h).count();
        assert_eq!(
            [count(1.0), count(9.0), count(17.0), count(25.0)],
            [16, 9, 4, 1]
        );
        // Level 1 m: half footprint of 3 cells = 0.75 m in from the bounds.
        let xs1: Vec<f64> = l.iter().filter(|p| p[2] == 1.0).map(|p| p[0]).collect();
        assert!((xs1.iter().cloned().fold(f64::INFINITY, f64::min) + 14.25).abs() < 1e-12);
        // Level 9 m: 15-cell footprint, 5.25 m in: -9.75, 0, 9.75.
        let mut xs9: Vec<f64> = l.iter().filter(|p| p[2] == 9.0).map(|p| p[0]).collect();
        xs9.sort_by(f64::total_cmp);
        xs9.dedup();
        assert_eq!(xs9, vec![-9.75, 0.0, 9.75]);
        assert!(l.contains(&[0.0, 0.0, 25.0]));
        assert!(l.iter().all(|p| b.contains(*p)));
    }

    #[test]
    fn greedy_picks_the_best_rate_point_first() {
        let c = Config::paper_sim();
        let mut map = prior_map(&c, terrain_mapping::Par::Seq).unwrap();
        let cov = map.covariance().to_vec();
        let (g, s, b) = paper();
        let lattice = build_lattice(&g, &s, &b, &[1.0, 9.0, 17.0, 25.0], 16);
        let all: Vec<usize> = (0..g.cells()).collect();
        let inputs = GreedyInputs {
            grid: g,
            sensor: &s,
            cov: &cov,
            counted: &all,
            form: ObjectiveForm::Rate,
            lambda_per_s: 0.0,
            max_speed_mps: 5.0,
            camera_rate_hz: 0.15,
            threads: 2,
            precision: Precision::F64,
        };
        let start = [7.5, 7.5, 8.66];
        let path = greedy_search(&inputs, &lattice, start, 4).unwrap();
        // f32 gains round differently but pick the same points here.
        let f32_inputs = GreedyInputs {
            precision: Precision::F32,
            ..inputs
        };
        assert_eq!(
            greedy_search(&f32_inputs, &lattice, start, 4).unwrap(),
            path
        );
        assert_eq!(path.len(), 5);
        assert_eq!(path[0], start);
        // Brute force the first choice.
        let n = g.cells();
        let mut best = (f64::NEG_INFINITY, [0.0; 3]);
        for p in &lattice {
            let mut cov2 = cov.clone();
            let var = s.variance(p[2]);
            let obs: Vec<_> = s
                .capture_blocks(&g, p[0], p[1], p[2])
                .into_iter()
                .map(|bl| (bl, var))
                .collect();
            predict_covariance_in_place(&g, &mut cov2, &obs, &mut Workspace::default(), 1).unwrap();
            let gain: f64 = (0..n).map(|i| cov[i * n + i] - cov2[i * n + i]).sum();
            let v = gain / (dist(start, *p) / 5.0).max(1.0 / 0.15);
            if v > best.0 {
                best = (v, *p);
            }
        }
        assert_eq!(path[1], best.1);
        // Predicted fusion makes the search move on rather than repeat a point forever.
        assert!(path[1..].windows(2).any(|w| w[0] != w[1]));
    }
}
