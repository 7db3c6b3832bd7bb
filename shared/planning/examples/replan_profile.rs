//! One paper-setting replan on the prior map, with its time split (precompute, lattice, CMA-ES).
//! Run: `cargo run --release -p terrain-planning --example replan_profile` (`THREADS=N` sets the
//! planner's worker threads, default all cores; `REPEATS=N` the replans timed, default 5). Shared
//! machines are noisy: the minimum and the median are printed.
use terrain_config::Config;
use terrain_config::Precision;
use terrain_mapping::{Par, SensorModel, prior_map};
use terrain_planning::objective::MapView;
use terrain_planning::planner::{Refiner, ReplanSettings, replan};

fn main() {
    let cfg = Config::paper_sim();
    let mut map = prior_map(&cfg, Par::Seq).unwrap();
    let cov = map.covariance().to_vec();
    let sensor = SensorModel::from_config(&cfg.sensor);
    let threads = std::env::var("THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let settings =
        ReplanSettings::paper_cmaes(&map.grid, &sensor, &cfg.flight, Precision::F32, threads);
    let view = MapView {
        grid: map.grid,
        mean: &map.mean,
        cov: &cov,
    };
    let repeats: usize = std::env::var("REPEATS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let mut totals = Vec::new();
    for _ in 0..repeats.max(1) {
        let t = std::time::Instant::now();
        let p = replan(
            Refiner::Cmaes,
            &settings,
            view,
            &sensor,
            [7.5, 7.5, 8.66],
            1,
        )
        .unwrap();
        println!(
            "total {:.3} s: precompute {:.3} s, lattice {:.3} s, cmaes {:.3} s ({} evaluations); plan {} measurements, {:.1} s",
            t.elapsed().as_secs_f64(),
            p.precompute_s,
            p.lattice_s,
            p.optimise_s,
            p.evaluations,
            p.evaluation.measurements,
            p.evaluation.duration_s
        );
        totals.push(t.elapsed().as_secs_f64());
    }
    totals.sort_by(f64::total_cmp);
    println!(
        "replan over {} runs: min {:.3} s, median {:.3} s",
        totals.len(),
        totals[0],
        totals[totals.len() / 2]
    );
}
