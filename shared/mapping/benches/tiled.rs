//! How the tiled map's costs grow with the field: for square fields of 1,600 to 1.8 million
//! 0.75 m cells, the prior build, one capture's fusion (15 x 15 cells at 9 m, and 2 x 2 blocks
//! at 25 m) and the memory its blocks take after flying lawnmower legs over a 60 x 60 m patch,
//! with the dense filter beside it where it fits. Prints a markdown table.
//!
//! Run: `cargo bench -p terrain-mapping --bench tiled` (threads: `TIPP_THREADS`, default 2).

use std::time::Instant;
use terrain_config::{Config, KernelKind};
use terrain_mapping::{
    GaussianMap, Grid, Kernel, Measurement, Par, SensorModel, TiledMap, TiledSpec, prior_covariance,
};

const SN2: f64 = 2.0137527074704766;

fn capture(sensor: &SensorModel, grid: &Grid, x: f64, y: f64, h: f64) -> Vec<Measurement> {
    sensor
        .capture_blocks(grid, x, y, h)
        .into_iter()
        .map(|block| Measurement {
            block,
            value: 0.6,
            variance: sensor.variance(h),
        })
        .collect()
}

/// Median and 90th percentile of `xs`, in milliseconds.
fn spread(mut xs: Vec<f64>) -> (f64, f64) {
    xs.sort_by(f64::total_cmp);
    let at = |q: f64| 1e3 * xs[((xs.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.9))
}

fn main() {
    // Cargo passes `--bench`; nothing else is read.
    let threads: usize = std::env::var("TIPP_THREADS").map_or(2, |t| t.parse().unwrap_or(2));
    let cfg = Config::paper_sim();
    let sensor = SensorModel::from_config(&cfg.sensor);
    let kernel = Kernel::new(
        KernelKind::Matern32,
        cfg.gp.length_scale_m,
        cfg.gp.signal_variance,
    );
    let spec = TiledSpec {
        tile_cells: 6,
        band_cells: terrain_config::MappingConfig::default().band(cfg.gp.length_scale_m) / 0.75,
    };
    println!(
        "| cells | prior build | fuse 225 (9 m) median / p90 | fuse 441 (25 m) median / p90 | blocks after 60 x 60 m | dense fuse 225 |"
    );
    println!("|---|---|---|---|---|---|");
    for side in [40usize, 80, 133, 400, 1333] {
        let grid = Grid::new(side, side, 0.75, 0.0, 0.0);
        let t0 = Instant::now();
        let mut map = TiledMap::new(grid, &kernel, SN2, 0.5, spec, threads).unwrap();
        let prior_s = t0.elapsed().as_secs_f64();
        // A 60 x 60 m patch (or the whole field) in the field's middle.
        let extent = side as f64 * 0.75;
        let (lo, hi) = (
            (extent / 2.0 - 30.0).max(0.0),
            (extent / 2.0 + 30.0).min(extent),
        );
        let mut low = Vec::new();
        let mut high = Vec::new();
        let mut row = 0;
        let mut y = lo;
        while y <= hi {
            let mut x = lo;
            while x <= hi {
                let xx = if row % 2 == 0 { x } else { hi - (x - lo) };
                let b = capture(&sensor, &grid, xx, y, 9.0);
                let t = Instant::now();
                map.fuse(&b).unwrap();
                low.push(t.elapsed().as_secs_f64());
                x += 10.0;
            }
            row += 1;
            y += 10.0;
        }
        for k in 0..12 {
            let b = capture(
                &sensor,
                &grid,
                lo + (k % 4) as f64 * 15.0,
                lo + (k / 4) as f64 * 20.0,
                25.0,
            );
            let t = Instant::now();
            map.fuse(&b).unwrap();
            high.push(t.elapsed().as_secs_f64());
        }
        let dense = if side <= 80 {
            let p = prior_covariance(&grid, &kernel, SN2, None, Par::Seq).unwrap();
            let mut d = GaussianMap::new(grid, 0.5, p).with_threads(threads);
            let mut times = Vec::new();
            for k in 0..10 {
                let b = capture(&sensor, &grid, 5.0 + k as f64 * 2.0, 10.0, 9.0);
                let t = Instant::now();
                d.fuse(&b).unwrap();
                times.push(t.elapsed().as_secs_f64());
            }
            format!("{:.1} ms", spread(times).0)
        } else {
            format!(
                "({:.1} GB: refused)",
                (grid.cells() as f64).powi(2) * 8.0 / 1e9
            )
        };
        let (l50, l90) = spread(low);
        let (h50, h90) = spread(high);
        println!(
            "| {} | {prior_s:.2} s | {l50:.1} / {l90:.1} ms | {h50:.1} / {h90:.1} ms | {:.0} MB (+ {:.0} MB prior) | {dense} |",
            grid.cells(),
            map.stored_bytes() as f64 / 1e6,
            map.prior_bytes() as f64 / 1e6,
        );
    }
}
