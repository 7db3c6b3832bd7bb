//! The faer kernels behind tr(S^-1 C), in f32 at M x M (`M=N`, default 700): the old route's
//! three (Cholesky, triangular inverse, triangular product, M^3 / 3 flops each) against a rank-64
//! update of a lower triangle (what the blocked elimination in `objective.rs` spends its flops on)
//! and a full matrix product. Best of 30 runs each, as GFLOPS.
//! Run: `cargo run --release -p terrain-planning --example trace_kernels`.
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{BlockStructure, matmul as lower_matmul};
use faer::{Accum, Mat, Par};
use std::time::Instant;

fn best(mut f: impl FnMut()) -> f64 {
    (0..30)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let m: usize = std::env::var("M")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(700);
    let a = Mat::<f32>::from_fn(m, m, |i, j| ((i * 7 + j * 13) % 17) as f32 / 17.0 - 0.5);
    let mut spd = Mat::<f32>::zeros(m, m);
    matmul(
        spd.as_mut(),
        Accum::Replace,
        a.as_ref(),
        a.transpose(),
        1.0 / m as f32,
        Par::Seq,
    );
    for i in 0..m {
        spd[(i, i)] += 1.0;
    }
    let mut stack = MemBuffer::new(
        faer::linalg::cholesky::llt::factor::cholesky_in_place_scratch::<f32>(
            m,
            Par::Seq,
            Default::default(),
        ),
    );
    let mut l = spd.clone();
    let chol = best(|| {
        l.copy_from(&spd);
        faer::linalg::cholesky::llt::factor::cholesky_in_place(
            l.as_mut(),
            Default::default(),
            Par::Seq,
            MemStack::new(&mut stack),
            Default::default(),
        )
        .expect("positive definite");
    });
    let mut x = Mat::<f32>::zeros(m, m);
    let inv = best(|| {
        faer::linalg::triangular_inverse::invert_lower_triangular(x.as_mut(), l.as_ref(), Par::Seq)
    });
    let mut s = Mat::<f32>::zeros(m, m);
    let xtx = best(|| {
        lower_matmul(
            s.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Replace,
            x.transpose(),
            BlockStructure::TriangularUpper,
            x.as_ref(),
            BlockStructure::TriangularLower,
            1.0,
            Par::Seq,
        )
    });
    let k = 64;
    let panel = Mat::<f32>::from_fn(m, k, |i, j| ((i * 5 + j * 11) % 19) as f32 / 19.0 - 0.5);
    let rank = best(|| {
        lower_matmul(
            s.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            panel.as_ref(),
            BlockStructure::Rectangular,
            panel.transpose(),
            BlockStructure::Rectangular,
            -1.0,
            Par::Seq,
        )
    });
    let mut c = Mat::<f32>::zeros(m, m);
    let gemm = best(|| {
        matmul(
            c.as_mut(),
            Accum::Replace,
            a.as_ref(),
            a.as_ref(),
            1.0,
            Par::Seq,
        )
    });
    let mf = (m as f64).powi(3);
    let rows = [
        ("Cholesky", chol, mf / 3.0),
        ("triangular inverse", inv, mf / 3.0),
        ("triangular product X^T X", xtx, mf / 3.0),
        ("rank-64 lower update", rank, (m * m * k) as f64),
        ("full matrix product", gemm, 2.0 * mf),
    ];
    println!("f32, M = {m}, one thread");
    for (name, t, flops) in rows {
        println!(
            "{name:26} {:8.3} ms {:7.1} GFLOPS",
            t * 1e3,
            flops / t / 1e9
        );
    }
}
