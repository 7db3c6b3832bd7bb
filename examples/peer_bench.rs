//! The Rust half of `scripts/bench_vs_numpy.py`: times our fusion update, objective and replan on
//! the paper prior, and writes the same inputs (covariance, the capture, the plans' captures) for
//! the numpy peer to time in the same run.
//!
//! Run: `cargo run --release --example peer_bench -- --out DIR [--side 40] [--repeats 5]`.
//! Writes `DIR/cov.npy` (n x n), `DIR/inputs.json` (the capture and the plans, as cell lists and
//! noise variances, and the interesting cells) and prints our timings as one JSON object.

use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::Instant;
use terrain_config::Config;
use terrain_mapping::{Block, GaussianMap, Grid, Measurement, Par, SensorModel, prior_map};
use terrain_planning::objective::{Evaluator, GainMethod, MapView, ObjectiveOptions};
use terrain_planning::planner::{Refiner, ReplanSettings, replan};
use terrain_planning::trajectory::{Trajectory, TrajectoryOptions};

struct Args {
    out: PathBuf,
    side: usize,
    repeats: usize,
}

fn args() -> Result<Args, String> {
    let mut a = Args {
        out: PathBuf::new(),
        side: 40,
        repeats: 5,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--out" => a.out = PathBuf::from(value()?),
            "--side" => a.side = value()?.parse().map_err(|e| format!("--side: {e}"))?,
            "--repeats" => a.repeats = value()?.parse().map_err(|e| format!("--repeats: {e}"))?,
            other => return Err(format!("unknown argument {other}")),
        }
    }
    if a.out.as_os_str().is_empty() {
        return Err("--out DIR is required".into());
    }
    Ok(a)
}

/// Minimum and median seconds of `repeats` runs of `f` (shared machines are noisy).
fn time<F: FnMut()>(repeats: usize, mut f: F) -> Value {
    let mut t: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    json!({"min_s": t[0], "median_s": t[t.len() / 2]})
}

fn blocks_json(grid: &Grid, obs: &[(Block, f64)]) -> Value {
    Value::Array(
        obs.iter()
            .map(|(b, var)| json!({"cells": b.indices(grid).collect::<Vec<usize>>(), "variance": var}))
            .collect(),
    )
}

/// Feasible 5-waypoint plans from the preset's start, seeded, as the objective benchmark draws
/// them (steps of a few metres, as CMA-ES proposes around a lattice path); with `sites`, only
/// plans that capture at least that often.
fn plans(c: &Config, ev: &Evaluator<'_>, count: usize, sites: Option<usize>) -> Vec<Vec<[f64; 3]>> {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2017);
    let f = &c.flight;
    let start = [f.start_x_m, f.start_y_m, f.start_altitude_m];
    let mut out = Vec::new();
    while out.len() < count {
        let mut w = vec![start];
        for _ in 0..4 {
            let last = w[w.len() - 1];
            w.push([
                (last[0] + rng.random_range(-8.0..8.0)).clamp(f.x_min_m, f.x_max_m),
                (last[1] + rng.random_range(-8.0..8.0)).clamp(f.y_min_m, f.y_max_m),
                rng.random_range(2.0..f.altitude_max_m),
            ]);
        }
        let e = ev.evaluate(&w);
        if e.feasible() && sites.is_none_or(|k| e.measurements >= k) {
            out.push(w);
        }
    }
    out
}

fn main() {
    let a = match args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("peer_bench: {e}");
            std::process::exit(2);
        }
    };
    if let Err(e) = std::fs::create_dir_all(&a.out) {
        eprintln!("peer_bench: {}: {e}", a.out.display());
        std::process::exit(1);
    }
    let cfg = Config::paper_sim_square(a.side);
    let mut map = prior_map(&cfg, Par::Seq).expect("the paper prior builds");
    let grid = map.grid;
    let n = grid.cells();
    let cov = map.covariance().to_vec();
    let sensor = SensorModel::from_config(&cfg.sensor);

    // One 15 x 15 capture at 8.66 m over the centre (m = 225).
    let h = 8.66;
    let capture: Vec<Measurement> = sensor
        .capture_blocks(&grid, 0.0, 0.0, h)
        .into_iter()
        .map(|block| Measurement {
            block,
            value: 0.6,
            variance: sensor.variance(h),
        })
        .collect();
    let mut fusion = serde_json::Map::new();
    for threads in [1usize, 2] {
        let base = GaussianMap::new(grid, 0.5, cov.clone()).with_threads(threads);
        let mut map = base.clone();
        // Restore the map outside the timed part: each update starts from the prior.
        let mut runs = Vec::new();
        for _ in 0..a.repeats.max(1) {
            map.clone_from(&base);
            let t0 = Instant::now();
            map.fuse(&capture).expect("the capture fuses");
            runs.push(t0.elapsed().as_secs_f64());
        }
        runs.sort_by(f64::total_cmp);
        fusion.insert(
            format!("t{threads}"),
            json!({"min_s": runs[0], "median_s": runs[runs.len() / 2]}),
        );
    }

    let view = MapView {
        grid,
        mean: &map.mean,
        cov: &cov,
    };
    let method = if n <= 4096 {
        GainMethod::Gram
    } else {
        GainMethod::Direct
    };
    let precision = cfg.planning.objective_precision;
    let ev = Evaluator::new(
        view,
        &sensor,
        ObjectiveOptions::paper_rate(&cfg.flight, precision),
        TrajectoryOptions::PAPER,
        method,
        1,
    );
    // Random plans, and long ones: at least 4 captures, as the paper replan at the start
    // returns (the peer's unit of work for a replan).
    let sets = [plans(&cfg, &ev, 8, None), plans(&cfg, &ev, 8, Some(4))];
    let sites_of = |set: &[Vec<[f64; 3]>]| -> Vec<Vec<[f64; 3]>> {
        set.iter()
            .map(|w| {
                let t = Trajectory::through(w, &TrajectoryOptions::PAPER).expect("feasible plan");
                ev.sites(&t)
                    .expect("sites")
                    .into_iter()
                    .map(|s| s.1)
                    .collect()
            })
            .collect()
    };
    let sites: Vec<Vec<Vec<[f64; 3]>>> = sets.iter().map(|s| sites_of(s)).collect();
    let per_plan = |v: Value, plans: usize| {
        json!({
            "min_s": v["min_s"].as_f64().unwrap_or(f64::NAN) / plans as f64,
            "median_s": v["median_s"].as_f64().unwrap_or(f64::NAN) / plans as f64,
        })
    };
    let mut objective = Vec::new();
    // Ours naive, kept for the peer to check its gains against.
    let mut gains: Vec<Vec<f64>> = Vec::new();
    for (set, sites) in sets.iter().zip(&sites) {
        let fast = per_plan(
            time(a.repeats, || {
                std::hint::black_box(set.iter().map(|w| ev.evaluate(w).value).sum::<f64>());
            }),
            set.len(),
        );
        let mut last = Vec::new();
        let naive = per_plan(
            time(a.repeats.min(3), || {
                last = sites.iter().map(|s| ev.gain_naive(s)).collect();
            }),
            set.len(),
        );
        let captures = sites.iter().map(Vec::len).sum::<usize>() as f64 / sites.len() as f64;
        objective.push(
            json!({"fast_per_plan": fast, "naive_per_plan": naive, "captures_per_plan": captures}),
        );
        gains.push(last);
    }

    let settings = ReplanSettings::paper_cmaes(&grid, &sensor, &cfg.flight, precision, 2);
    let start = [
        cfg.flight.start_x_m,
        cfg.flight.start_y_m,
        cfg.flight.start_altitude_m,
    ];
    let mut evaluations = 0;
    let replan_time = time(a.repeats.min(3), || {
        let p = replan(Refiner::Cmaes, &settings, view, &sensor, start, 1).expect("replan");
        evaluations = p.evaluations;
    });

    terrain_record::formats::write_npy(&a.out.join("cov.npy"), n, n, &cov)
        .expect("cov.npy is written");
    let inputs = json!({
        "cells": n,
        "capture": blocks_json(&grid, &capture.iter().map(|m| (m.block, m.variance)).collect::<Vec<_>>()),
        "plan_sets": sites.iter().map(|set| set.iter().map(|s| s.iter().map(|&p| blocks_json(&grid, &ev.observations(p))).collect::<Vec<_>>()).collect::<Vec<_>>()).collect::<Vec<_>>(),
        "plan_gains": gains,
        "interesting": ev.interesting_cells(),
    });
    let path = a.out.join("inputs.json");
    std::fs::write(&path, inputs.to_string()).expect("inputs.json is written");
    let ours = json!({
        "cells": n,
        "capture_measurements": capture.len(),
        "fusion_update": fusion,
        "objective_random_plans": objective[0],
        "objective_long_plans": objective[1],
        "replan_2_threads": replan_time,
        "replan_evaluations": evaluations,
        "precision": format!("{precision:?}"),
    });
    println!("{ours}");
}
