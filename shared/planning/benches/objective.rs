//! Planner benchmarks.
//!
//! - `objective/*`: one evaluation of the informative objective on a fixed set of feasible
//!   5-waypoint plans (drawn once with a fixed seed), fast batch gain in f64 and f32 against the
//!   naive copy-and-fuse-each-capture reference, at n = 1600 (the paper map) and n = 6400.
//! - `replan/paper_cmaes`: one full replan with the paper's settings (lattice search, then CMA-ES
//!   with population 25 for 45 iterations, all cores) on the prior map at n = 1600.
//!
//! Run: `cargo bench -p terrain-planning --bench objective`

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use terrain_config::Config;
use terrain_config::Precision;
use terrain_mapping::{Par, SensorModel, prior_map};
use terrain_planning::objective::{Evaluator, GainMethod, MapView, ObjectiveOptions};
use terrain_planning::planner::{Refiner, ReplanSettings, replan};
use terrain_planning::trajectory::{Trajectory, TrajectoryOptions};

fn options(c: &Config, precision: Precision) -> ObjectiveOptions {
    ObjectiveOptions::paper_rate(&c.flight, precision)
}

/// Feasible random plans from the paper's start, seeded.
fn plans(c: &Config, ev: &Evaluator<'_>, count: usize) -> Vec<Vec<[f64; 3]>> {
    let mut rng = ChaCha8Rng::seed_from_u64(2017);
    let f = &c.flight;
    let start = [f.start_x_m, f.start_y_m, f.start_altitude_m];
    let mut out = Vec::new();
    while out.len() < count {
        let mut w = vec![start];
        let mut last = start;
        for _ in 0..4 {
            // Steps of a few metres, as CMA-ES proposes around a lattice path.
            let p = [
                (last[0] + rng.random_range(-8.0..8.0)).clamp(f.x_min_m, f.x_max_m),
                (last[1] + rng.random_range(-8.0..8.0)).clamp(f.y_min_m, f.y_max_m),
                rng.random_range(2.0..f.altitude_max_m),
            ];
            w.push(p);
            last = p;
        }
        if ev.evaluate(&w).feasible() {
            out.push(w);
        }
    }
    out
}

fn objective(c: &mut Criterion) {
    let mut g = c.benchmark_group("objective");
    g.sample_size(10);
    for side in [40usize, 80] {
        let cfg = Config::paper_sim_square(side);
        let mut map = prior_map(&cfg, Par::Seq).unwrap();
        let cov = map.covariance().to_vec();
        let sensor = SensorModel::from_config(&cfg.sensor);
        let view = MapView {
            grid: map.grid,
            mean: &map.mean,
            cov: &cov,
        };
        let n = map.grid.cells();
        let method = if n <= 4096 {
            GainMethod::Gram
        } else {
            GainMethod::Direct
        };
        let evaluator = |precision| {
            Evaluator::new(
                view,
                &sensor,
                options(&cfg, precision),
                TrajectoryOptions::PAPER,
                method,
                1,
            )
        };
        let (f64_ev, f32_ev) = (evaluator(Precision::F64), evaluator(Precision::F32));
        let set = plans(&cfg, &f64_ev, 8);
        let sites: Vec<Vec<[f64; 3]>> = set
            .iter()
            .map(|w| {
                let t = Trajectory::through(w, &TrajectoryOptions::PAPER).unwrap();
                f64_ev.sites(&t).unwrap().into_iter().map(|s| s.1).collect()
            })
            .collect();
        g.bench_function(BenchmarkId::new("fast_f64_per_8_plans", n), |b| {
            b.iter(|| {
                set.iter()
                    .map(|w| f64_ev.evaluate(black_box(w)).value)
                    .sum::<f64>()
            })
        });
        g.bench_function(BenchmarkId::new("fast_f32_per_8_plans", n), |b| {
            b.iter(|| {
                set.iter()
                    .map(|w| f32_ev.evaluate(black_box(w)).value)
                    .sum::<f64>()
            })
        });
        g.bench_function(BenchmarkId::new("naive_per_8_plans", n), |b| {
            b.iter(|| {
                sites
                    .iter()
                    .map(|s| f64_ev.gain_naive(black_box(s)))
                    .sum::<f64>()
            })
        });
    }
    g.finish();
}

fn full_replan(c: &mut Criterion) {
    let cfg = Config::paper_sim();
    let mut map = prior_map(&cfg, Par::Seq).unwrap();
    let cov = map.covariance().to_vec();
    let sensor = SensorModel::from_config(&cfg.sensor);
    let mut g = c.benchmark_group("replan");
    g.sample_size(10);
    for (label, precision) in [
        ("paper_cmaes_f32", Precision::F32),
        ("paper_cmaes_f64", Precision::F64),
    ] {
        let settings = ReplanSettings::paper_cmaes(&map.grid, &sensor, &cfg.flight, precision, 0);
        let view = MapView {
            grid: map.grid,
            mean: &map.mean,
            cov: &cov,
        };
        g.bench_function(label, |b| {
            b.iter(|| {
                replan(
                    Refiner::Cmaes,
                    &settings,
                    view,
                    &sensor,
                    [7.5, 7.5, 8.66],
                    1,
                )
                .unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, objective, full_replan);
criterion_main!(benches);
