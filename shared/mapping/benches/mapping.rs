//! Mapping benchmarks: prior build at n = 1600 and 6400; one fusion update at n = 1600 for a
//! 15 x 15 capture at 8.66 m (m = 225), a 2 x 2-block capture at 25 m (m = 400) and, for
//! comparison with the reference figure, a 13 x 13 capture at 7.5 m (m = 169), on 1 and 2 threads
//! (`fuse_tN`), and a 15 x 15 capture at n = 6400 on 2 threads. "fuse" is a frame into a map that
//! is fusing a stream (the lazily mirrored storage); "fuse+snapshot" adds writing the full
//! symmetric covariance out, as a snapshot does. "roofline" times the downdate alone next to a
//! GEMM of the same shape.
//!
//! Run: `cargo bench -p terrain-mapping --bench mapping`

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use terrain_config::{Config, KernelKind};
use terrain_mapping::{GaussianMap, Grid, Kernel, Measurement, Par, SensorModel, prior_covariance};

fn paper_kernel() -> Kernel {
    Kernel::new(KernelKind::Matern32, 1.3f64.exp() * 0.75, 0.6f64.exp())
}

fn grid(side: usize) -> Grid {
    // Same 0.75 m cells; the 6400-cell map is 60 x 60 m.
    let origin = -(side as f64) * 0.75 / 2.0 + 0.75;
    Grid::new(side, side, 0.75, origin, origin)
}

fn prior(c: &mut Criterion) {
    let mut g = c.benchmark_group("prior_build");
    g.sample_size(10);
    for side in [40usize, 80] {
        let gr = grid(side);
        g.bench_with_input(BenchmarkId::new("seq", gr.cells()), &gr, |b, gr| {
            b.iter(|| {
                prior_covariance(black_box(gr), &paper_kernel(), 0.7f64.exp(), None, Par::Seq)
                    .unwrap()
            })
        });
    }
    g.finish();
}

fn capture(sensor: &SensorModel, gr: &Grid, h: f64) -> Vec<Measurement> {
    sensor
        .capture_blocks(gr, 0.0, 0.0, h)
        .into_iter()
        .map(|block| Measurement {
            block,
            value: 0.6,
            variance: sensor.variance(h),
        })
        .collect()
}

fn fusion(c: &mut Criterion) {
    let sensor = SensorModel::from_config(&Config::paper_sim().sensor);
    let cases: [(usize, &str, f64, &[usize]); 4] = [
        (40, "m169_7.5m", 7.5, &[1]),
        (40, "m225_8.66m", 8.66, &[1, 2]),
        (40, "m400_25m", 25.0, &[1, 2]),
        (80, "m225_8.66m", 8.66, &[2]),
    ];
    for (side, label, h, threads) in cases {
        let gr = grid(side);
        let p = prior_covariance(&gr, &paper_kernel(), 0.7f64.exp(), None, Par::Seq).unwrap();
        let batch = capture(&sensor, &gr, h);
        let mut g = c.benchmark_group(format!("fusion_update_n{}", gr.cells()));
        if side > 40 {
            g.sample_size(10);
        }
        for &t in threads {
            let mut base = GaussianMap::new(gr, 0.5, p.clone()).with_threads(t);
            // One frame first, so the benchmark sees a map in the middle of a stream.
            base.fuse(&batch).unwrap();
            g.bench_function(BenchmarkId::new(format!("fuse_t{t}"), label), |b| {
                b.iter_batched_ref(
                    || base.clone(),
                    |map| map.fuse(black_box(&batch)).unwrap(),
                    criterion::BatchSize::LargeInput,
                )
            });
            if side == 40 && t == 1 {
                let mut out = vec![0.0; gr.cells() * gr.cells()];
                g.bench_function(BenchmarkId::new("fuse+snapshot_t1", label), |b| {
                    b.iter_batched_ref(
                        || base.clone(),
                        |map| {
                            map.fuse(black_box(&batch)).unwrap();
                            map.covariance_into(&mut out);
                        },
                        criterion::BatchSize::LargeInput,
                    )
                });
            }
        }
        g.finish();
    }
}

/// The downdate alone (n^2 m flops on the lower triangle) next to a plain GEMM of the same inner
/// dimension (2 n^2 m flops), one thread: the machine's dense rate the fusion is measured against.
/// GFLOP/s = flops / time.
fn roofline(c: &mut Criterion) {
    let (n, m) = (1600usize, 225usize);
    let w = faer::Mat::<f64>::from_fn(n, m, |i, j| ((i * 7 + j * 13) % 17) as f64 * 1e-3);
    let mut g = c.benchmark_group("roofline_n1600_m225");
    let mut cov = vec![0.0; n * n];
    g.bench_function("lower_downdate_t1", |b| {
        b.iter(|| {
            terrain_mapping::fusion::lower_downdate(&mut cov, n, w.as_ref(), 1);
        })
    });
    let mut out = faer::Mat::<f64>::zeros(n, n);
    g.bench_function("gemm_t1", |b| {
        b.iter(|| {
            faer::linalg::matmul::matmul(
                out.as_mut(),
                faer::Accum::Add,
                w.as_ref(),
                w.transpose(),
                -1.0,
                Par::Seq,
            );
        })
    });
    g.finish();
}

criterion_group!(benches, fusion, roofline, prior);
criterion_main!(benches);
