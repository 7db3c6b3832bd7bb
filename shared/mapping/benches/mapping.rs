//! Mapping benchmarks: prior build at n = 1600 and 6400; one fusion update at n = 1600 for a
//! 15 x 15 capture at 8.66 m (m = 225), a 2 x 2-block capture at 25 m (m = 400) and, for
//! comparison with the reference figure, a 13 x 13 capture at 7.5 m (m = 169). Single-threaded
//! (`Par::Seq`). "fuse" is a frame into a map that is fusing a stream (the lazily mirrored
//! storage); "fuse+snapshot" adds writing the full symmetric covariance out, as a snapshot does.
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

fn fusion(c: &mut Criterion) {
    let gr = grid(40);
    let p = prior_covariance(&gr, &paper_kernel(), 0.7f64.exp(), None, Par::Seq).unwrap();
    let sensor = SensorModel::from_config(&Config::paper_sim().sensor);
    let mut g = c.benchmark_group("fusion_update_n1600");
    for (label, h) in [("m169_7.5m", 7.5), ("m225_8.66m", 8.66), ("m400_25m", 25.0)] {
        let batch: Vec<Measurement> = sensor
            .capture_blocks(&gr, 0.0, 0.0, h)
            .into_iter()
            .map(|block| Measurement {
                block,
                value: 0.6,
                variance: sensor.variance(h),
            })
            .collect();
        let mut base = GaussianMap::new(gr, 0.5, p.clone());
        // One frame first, so the benchmark sees a map in the middle of a stream.
        base.fuse(&batch).unwrap();
        g.bench_function(BenchmarkId::new("fuse", label), |b| {
            b.iter_batched_ref(
                || base.clone(),
                |map| map.fuse(black_box(&batch)).unwrap(),
                criterion::BatchSize::LargeInput,
            )
        });
        let mut out = vec![0.0; gr.cells() * gr.cells()];
        g.bench_function(BenchmarkId::new("fuse+snapshot", label), |b| {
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
    g.finish();
}

criterion_group!(benches, fusion, prior);
criterion_main!(benches);
