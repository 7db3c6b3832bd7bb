//! Kalman-filter fusion of block measurements into the GP-initialised map (Eqs. kf_mean, kf_cov).
//!
//! H is never formed. Row j of H averages the cells of block j, so P H^T is a sum of P's columns
//! and H P H^T a sum of rows of that. With S = H P H^T + R = L L^T and W = P H^T L^-T:
//!
//!   mu <- mu + W L^-1 (z - H mu),    P <- P - W W^T.
//!
//! The downdate touches only the lower triangle (then mirrors it), so P stays exactly symmetric,
//! and the work per frame is O(n^2 m) whatever came before.
//!
//! The two dense stages, the triangular solve and the downdate, split into pieces that share no
//! output (row chunks of W, column panels of P) and run on up to `threads` threads. Every piece is
//! computed by the same single-threaded kernel whatever the thread count, so a map is bit for bit
//! the same on one thread or many.

use crate::grid::Grid;
use crate::sensor::{Block, Measurement};
use faer::{Accum, MatMut, MatRef, Par, Side};
use terrain_optim::parallel::for_each;

/// Why a batch was refused. The map is unchanged whenever one of these is returned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    #[error("measurement {index}: block {block:?} lies outside the {rows} x {cols} map")]
    BlockOutOfRange {
        index: usize,
        block: Block,
        rows: usize,
        cols: usize,
    },
    #[error("measurement {index}: value = {value} is not finite")]
    BadValue { index: usize, value: f64 },
    #[error("measurement {index}: variance = {variance} must be finite and > 0")]
    BadVariance { index: usize, variance: f64 },
    #[error("innovation covariance is not positive definite (pivot {index}); the map is unchanged")]
    NotPositiveDefinite { index: usize },
    #[error("the map's covariance was let go when the mission ended: nothing more is fused")]
    Released,
}

/// Scratch buffers reused across updates so a steady stream of frames does not allocate.
#[derive(Debug, Default, Clone)]
pub struct Workspace {
    pht: Vec<f64>,
    s: Vec<f64>,
    innov: Vec<f64>,
}

/// Something observed: a block and its noise variance (no value needed to update covariance).
pub trait Observation {
    fn block(&self) -> Block;
    fn variance(&self) -> f64;
}

impl Observation for Measurement {
    fn block(&self) -> Block {
        self.block
    }
    fn variance(&self) -> f64 {
        self.variance
    }
}

impl Observation for (Block, f64) {
    fn block(&self) -> Block {
        self.0
    }
    fn variance(&self) -> f64 {
        self.1
    }
}

/// Checks a batch before anything is touched, naming the first bad measurement.
pub fn validate(grid: &Grid, batch: &[Measurement]) -> Result<(), FusionError> {
    for (index, m) in batch.iter().enumerate() {
        validate_observation(grid, index, m)?;
        if !m.value.is_finite() {
            return Err(FusionError::BadValue {
                index,
                value: m.value,
            });
        }
    }
    Ok(())
}

pub(crate) fn validate_observation(
    grid: &Grid,
    index: usize,
    o: &impl Observation,
) -> Result<(), FusionError> {
    let block = o.block();
    if !block.fits(grid) {
        return Err(FusionError::BlockOutOfRange {
            index,
            block,
            rows: grid.rows,
            cols: grid.cols,
        });
    }
    let variance = o.variance();
    if !(variance.is_finite() && variance > 0.0) {
        return Err(FusionError::BadVariance { index, variance });
    }
    Ok(())
}

/// Which parts of a column-major covariance buffer hold valid values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Storage {
    /// Both triangles (the matrix is exactly symmetric).
    Full,
    /// The lower triangle with the diagonal; the strict upper triangle is stale.
    Lower,
}

/// One KF update of `cov` (n x n, symmetric, dense) and optionally `mean` with a batch.
/// `values` is Some exactly when `mean` is. Validation happens first; on any error nothing changes.
/// `input` says what `cov` holds; `output` what it must hold afterwards (`Lower` skips the
/// mirroring pass, for owners that mirror lazily). `threads`: 0 means every core.
fn kalman_update<O: Observation>(
    grid: &Grid,
    cov: &mut [f64],
    mean: Option<(&mut [f64], &[f64])>,
    obs: &[O],
    ws: &mut Workspace,
    threads: usize,
    (input, output): (Storage, Storage),
) -> Result<(), FusionError> {
    let n = grid.cells();
    assert_eq!(cov.len(), n * n, "covariance is not n x n");
    for (i, o) in obs.iter().enumerate() {
        validate_observation(grid, i, o)?;
    }
    let m = obs.len();
    if m == 0 {
        return Ok(());
    }

    // P H^T, column j = weighted sum of P's columns over block j. Column c is contiguous; with
    // only the lower triangle valid, its rows above c are read from row c instead.
    ws.pht.clear();
    ws.pht.resize(n * m, 0.0);
    for (j, o) in obs.iter().enumerate() {
        let b = o.block();
        let w = 1.0 / b.cells() as f64;
        let dst = &mut ws.pht[j * n..(j + 1) * n];
        for c in b.indices(grid) {
            let (start, col) = match input {
                Storage::Full => (0, &cov[c * n..(c + 1) * n]),
                Storage::Lower => {
                    for (r, d) in dst[..c].iter_mut().enumerate() {
                        *d += w * cov[c + r * n];
                    }
                    (c, &cov[c * n + c..(c + 1) * n])
                }
            };
            for (d, s) in dst[start..].iter_mut().zip(col) {
                *d += w * s;
            }
        }
    }

    // S = H P H^T + R, column-major m x m.
    ws.s.clear();
    ws.s.resize(m * m, 0.0);
    // Column by column of P H^T, so each column is read while it is in cache.
    for j in 0..m {
        let col = &ws.pht[j * n..(j + 1) * n];
        for (i, o) in obs.iter().enumerate() {
            let b = o.block();
            let mut acc = 0.0;
            for c in b.indices(grid) {
                acc += col[c];
            }
            ws.s[i + j * m] = (1.0 / b.cells() as f64) * acc;
        }
    }
    for (i, o) in obs.iter().enumerate() {
        ws.s[i + i * m] += o.variance();
    }
    average_triangles(&mut ws.s, m);
    let s = MatRef::from_column_major_slice(&ws.s, m, m);
    let llt = s.llt(Side::Lower).map_err(
        |faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }| {
            FusionError::NotPositiveDefinite { index }
        },
    )?;
    let l = llt.L();

    // W^T = L^-1 (P H^T)^T, in place: afterwards ws.pht holds W (n x m, column-major). Rows of W
    // are independent right-hand sides, solved in chunks.
    {
        let g = MatMut::from_column_major_slice_mut(&mut ws.pht, n, m);
        for_each(threads, row_chunks(g, SOLVE_ROWS), |chunk| {
            faer::linalg::triangular_solve::solve_lower_triangular_in_place(
                l,
                chunk.transpose_mut(),
                Par::Seq,
            )
        });
    }
    let w = MatRef::from_column_major_slice(&ws.pht, n, m);

    if let Some((mean, values)) = mean {
        // y = L^-1 (z - H mu); mu += W y.
        ws.innov.clear();
        for (o, &z) in obs.iter().zip(values) {
            let b = o.block();
            let hm: f64 = b.indices(grid).map(|c| mean[c]).sum::<f64>() / b.cells() as f64;
            ws.innov.push(z - hm);
        }
        let y = MatMut::from_column_major_slice_mut(&mut ws.innov, m, 1);
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, y, Par::Seq);
        let y = MatRef::from_column_major_slice(&ws.innov, m, 1);
        let mu = MatMut::from_column_major_slice_mut(mean, n, 1);
        faer::linalg::matmul::matmul(mu, Accum::Add, w, y, 1.0, Par::Seq);
    }

    lower_downdate(cov, n, w, threads);
    if output == Storage::Full {
        mirror_lower(cov, n);
    }
    Ok(())
}

/// Averages the two triangles of an m x m matrix so it is symmetric to the last bit (S before
/// its factorisation).
pub(crate) fn average_triangles(s: &mut [f64], m: usize) {
    for j in 0..m {
        for i in j + 1..m {
            let v = 0.5 * (s[i + j * m] + s[j + i * m]);
            s[i + j * m] = v;
            s[j + i * m] = v;
        }
    }
}

/// Rows of W per solve chunk: enough right-hand sides for the solve's inner products to run at
/// GEMM speed, few enough that two threads share a 1600-cell map evenly.
const SOLVE_ROWS: usize = 192;

/// Column width of a downdate panel: the panel's rows of W (PANEL x m) stay in cache while the
/// rows below stream past them.
const PANEL: usize = 128;

/// Splits a matrix into row chunks of at most `rows` rows (disjoint views, so threads may own one
/// each).
pub(crate) fn row_chunks(mut a: MatMut<'_, f64>, rows: usize) -> Vec<MatMut<'_, f64>> {
    let mut out = Vec::with_capacity(a.nrows().div_ceil(rows));
    while a.nrows() > rows {
        let (top, rest) = a.split_at_row_mut(rows);
        out.push(top);
        a = rest;
    }
    out.push(a);
    out
}

/// P <- P - W W^T on the lower triangle (with the diagonal) of a column-major n x n buffer; the
/// strict upper triangle is left stale. Column panel [j, j + PANEL) takes rows j.. in one GEMM, so
/// only a PANEL-wide strip above the diagonal is computed twice. Panels own disjoint columns, and
/// the first (tallest) are handed out first.
pub fn lower_downdate(cov: &mut [f64], n: usize, w: MatRef<'_, f64>, threads: usize) {
    assert_eq!(cov.len(), n * n, "covariance is not n x n");
    let panels: Vec<(usize, &mut [f64])> = cov
        .chunks_mut(PANEL * n)
        .enumerate()
        .map(|(p, cols)| (p * PANEL, cols))
        .collect();
    for_each(threads, panels, |(j, cols)| {
        let width = cols.len() / n;
        let rows = n - j;
        let dst = MatMut::from_column_major_slice_with_stride_mut(&mut cols[j..], rows, width, n);
        faer::linalg::matmul::matmul(
            dst,
            Accum::Add,
            w.subrows(j, rows),
            w.subrows(j, width).transpose(),
            -1.0,
            Par::Seq,
        );
    });
}

/// Copies the strict lower triangle of a column-major n x n matrix onto its upper triangle, in
/// tiles so both sides stay in cache.
pub fn mirror_lower(a: &mut [f64], n: usize) {
    const T: usize = 64;
    for jb in (0..n).step_by(T) {
        for ib in (jb..n).step_by(T) {
            for j in jb..(jb + T).min(n) {
                let i0 = ib.max(j + 1);
                for i in i0..(ib + T).min(n) {
                    // (i, j) with i > j is lower; its mirror (j, i) sits at j + i n.
                    a[j + i * n] = a[i + j * n];
                }
            }
        }
    }
}

/// The map: a Gaussian over every cell, mean and dense covariance.
///
/// Fusion keeps only the covariance's lower triangle current and mirrors it when someone asks
/// for the whole matrix ([`GaussianMap::covariance`], [`GaussianMap::covariance_into`]): a
/// stream of frames between snapshots pays for one mirroring pass, not one per frame.
#[derive(Debug, Clone)]
pub struct GaussianMap {
    pub grid: Grid,
    pub mean: Vec<f64>,
    /// n x n column-major; exactly symmetric when `upper_stale` is false.
    cov: Vec<f64>,
    upper_stale: bool,
    /// Batches fused so far.
    pub frames_fused: u64,
    /// Measurements fused so far.
    pub measurements_fused: u64,
    /// Threads of the dense kernels (0: every core). The result does not depend on it.
    threads: usize,
    ws: Workspace,
}

impl GaussianMap {
    /// A map with constant mean and the given prior covariance.
    pub fn new(grid: Grid, prior_mean: f64, prior_cov: Vec<f64>) -> Self {
        let n = grid.cells();
        assert_eq!(prior_cov.len(), n * n, "prior covariance is not n x n");
        Self {
            grid,
            mean: vec![prior_mean; n],
            cov: prior_cov,
            upper_stale: false,
            frames_fused: 0,
            measurements_fused: 0,
            threads: 1,
            ws: Workspace::default(),
        }
    }

    /// Threads for the dense kernels (default 1; 0 means every core). The map is the same bit for
    /// bit whatever the count.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads;
        self
    }

    pub fn cells(&self) -> usize {
        self.grid.cells()
    }

    /// The full covariance (n x n, symmetric; row-major and column-major orders coincide).
    pub fn covariance(&mut self) -> &[f64] {
        if self.upper_stale {
            mirror_lower(&mut self.cov, self.grid.cells());
            self.upper_stale = false;
        }
        &self.cov
    }

    /// Mean and full covariance together (mirroring first if needed), e.g. to write a snapshot.
    pub fn mean_and_covariance(&mut self) -> (&[f64], &[f64]) {
        self.covariance();
        (&self.mean, &self.cov)
    }

    /// Copies the full covariance into `dst` (n x n), mirroring on the way if needed: how a
    /// snapshot is written without touching the map.
    pub fn covariance_into(&self, dst: &mut [f64]) {
        let n = self.grid.cells();
        assert_eq!(dst.len(), n * n, "destination is not n x n");
        dst.copy_from_slice(&self.cov);
        if self.upper_stale {
            mirror_lower(dst, n);
        }
    }

    /// Variance of every cell (the covariance diagonal).
    pub fn variances(&self) -> Vec<f64> {
        diagonal(&self.cov, self.cells())
    }

    pub fn trace(&self) -> f64 {
        let n = self.cells();
        (0..n).map(|i| self.cov[i * n + i]).sum()
    }

    /// Fuses one frame (a batch of measurements). On error the map is unchanged.
    pub fn fuse(&mut self, batch: &[Measurement]) -> Result<(), FusionError> {
        validate(&self.grid, batch)?;
        let values: Vec<f64> = batch.iter().map(|m| m.value).collect();
        let (input, output) = self.plan_storage(batch);
        kalman_update(
            &self.grid,
            &mut self.cov,
            Some((&mut self.mean, &values)),
            batch,
            &mut self.ws,
            self.threads,
            (input, output),
        )?;
        self.upper_stale = output == Storage::Lower;
        self.frames_fused += 1;
        self.measurements_fused += batch.len() as u64;
        Ok(())
    }

    /// Covariance-only update, for planning: what P would become after observing these blocks.
    /// The covariance does not depend on the measured values.
    pub fn predict_covariance<O: Observation>(&mut self, obs: &[O]) -> Result<(), FusionError> {
        let (input, output) = self.plan_storage(obs);
        kalman_update(
            &self.grid,
            &mut self.cov,
            None,
            obs,
            &mut self.ws,
            self.threads,
            (input, output),
        )?;
        self.upper_stale = output == Storage::Lower;
        Ok(())
    }

    /// The downdate always leaves the upper triangle stale (it is mirrored when someone asks
    /// for the whole matrix). Small batches (under a quarter of the map's cells) read a stale
    /// upper triangle through the lower one; large ones touch almost every column, so the map is
    /// mirrored first and their gather reads whole columns.
    fn plan_storage<O: Observation>(&mut self, obs: &[O]) -> (Storage, Storage) {
        let n = self.grid.cells();
        let cells: usize = obs.iter().map(|o| o.block().cells()).sum();
        if self.upper_stale && cells * 4 > n {
            mirror_lower(&mut self.cov, n);
            self.upper_stale = false;
        }
        let input = if self.upper_stale {
            Storage::Lower
        } else {
            Storage::Full
        };
        (input, Storage::Lower)
    }
}

/// The diagonal of a square n x n matrix stored densely (variances of a covariance).
pub fn diagonal(a: &[f64], n: usize) -> Vec<f64> {
    (0..n).map(|i| a[i * n + i]).collect()
}

/// Covariance-only update of a bare covariance buffer (a planner's local copy, say).
pub fn predict_covariance_in_place<O: Observation>(
    grid: &Grid,
    cov: &mut [f64],
    obs: &[O],
    ws: &mut Workspace,
    threads: usize,
) -> Result<(), FusionError> {
    kalman_update(
        grid,
        cov,
        None,
        obs,
        ws,
        threads,
        (Storage::Full, Storage::Full),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::{Kernel, prior_covariance};
    use crate::sensor::SensorModel;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use terrain_config::{Config, KernelKind};

    fn paper_map() -> (GaussianMap, SensorModel) {
        let grid = Grid::new(40, 40, 0.75, -14.25, -14.25);
        let k = Kernel::new(KernelKind::Matern32, 1.3f64.exp() * 0.75, 0.6f64.exp());
        let p = prior_covariance(&grid, &k, 0.7f64.exp(), None, Par::Seq).unwrap();
        let s = SensorModel::from_config(&Config::paper_sim().sensor);
        (GaussianMap::new(grid, 0.5, p), s)
    }

    fn capture(
        map: &GaussianMap,
        s: &SensorModel,
        x: f64,
        y: f64,
        h: f64,
        z: f64,
    ) -> Vec<Measurement> {
        s.capture_blocks(&map.grid, x, y, h)
            .into_iter()
            .map(|block| Measurement {
                block,
                value: z,
                variance: s.variance(h),
            })
            .collect()
    }

    /// Dense reference: the textbook update with an explicit H, straight from Eq. (kf_cov).
    fn dense_reference(map: &GaussianMap, batch: &[Measurement]) -> (Vec<f64>, Vec<f64>) {
        let n = map.cells();
        let m = batch.len();
        let h = faer::Mat::from_fn(m, n, |i, c| {
            let b = batch[i].block;
            if b.indices(&map.grid).any(|k| k == c) {
                1.0 / b.cells() as f64
            } else {
                0.0
            }
        });
        let full = map.clone().covariance().to_vec();
        let p = MatRef::from_column_major_slice(&full, n, n);
        let pht = p * h.transpose();
        let mut s = &h * &pht;
        for i in 0..m {
            s[(i, i)] += batch[i].variance;
        }
        let sinv = faer::linalg::solvers::DenseSolveCore::inverse(&s.llt(Side::Lower).unwrap());
        let k = &pht * &sinv;
        let mu = MatRef::from_column_major_slice(&map.mean, n, 1);
        let z = faer::Mat::from_fn(m, 1, |i, _| batch[i].value);
        let v = &z - &h * mu;
        let new_mu = mu + &k * &v;
        let new_p = p - &k * &h * p;
        (
            (0..n).map(|i| new_mu[(i, 0)]).collect(),
            (0..n * n).map(|i| new_p[(i % n, i / n)]).collect(),
        )
    }

    fn max_diff(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    /// One capture on the paper prior (Tr(P) = 387.3199): at (7.5, 7.5) and at the coverage
    /// start (-10, -10), both 8.66 m up.
    #[test]
    fn parity_single_captures() {
        for (x, y, value, measurements, trace) in [
            (7.5, 7.5, 0.7, 225, 331.8561),
            (-10.0, -10.0, 0.3, 14 * 14, 339.3582),
        ] {
            let (mut map, s) = paper_map();
            assert!((map.trace() - 387.3199).abs() < 1e-3);
            let batch = capture(&map, &s, x, y, 8.66, value);
            assert_eq!(batch.len(), measurements);
            map.fuse(&batch).unwrap();
            assert!(
                (map.trace() - trace).abs() < 1e-3,
                "({x}, {y}): Tr(P) = {}",
                map.trace()
            );
        }
    }

    #[test]
    fn matches_dense_textbook_update_with_multiresolution_h() {
        let (map0, s) = paper_map();
        // 17 m: 2 x 2 blocks, partial blocks at the far edges.
        let mut batch = capture(&map0, &s, 3.0, -4.0, 17.0, 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for m in &mut batch {
            m.value = rng.random::<f64>();
        }
        let (want_mu, want_p) = dense_reference(&map0, &batch);
        let mut map = map0.clone();
        map.fuse(&batch).unwrap();
        assert!(max_diff(&map.mean, &want_mu) < 1e-9);
        assert!(max_diff(map.covariance(), &want_p) < 1e-9);
    }

    #[test]
    fn sequential_frames_equal_one_batch() {
        let (map0, s) = paper_map();
        let frames = [
            capture(&map0, &s, 7.5, 7.5, 8.66, 0.8),
            capture(&map0, &s, -6.0, 2.0, 17.0, 0.2),
            capture(&map0, &s, 0.0, -9.0, 4.0, 0.5),
        ];
        let mut seq = map0.clone();
        for f in &frames {
            seq.fuse(f).unwrap();
        }
        let all: Vec<Measurement> = frames.concat();
        let mut batch = map0.clone();
        batch.fuse(&all).unwrap();
        assert!(max_diff(&seq.mean, &batch.mean) < 1e-9);
        assert!(max_diff(seq.covariance(), batch.covariance()) < 1e-9);
    }

    #[test]
    fn thread_count_does_not_change_a_bit() {
        let (map0, s) = paper_map();
        // A small batch into the lazily mirrored map, a whole-map one at 25 m, then a low one.
        let frames = [
            capture(&map0, &s, 7.5, 7.5, 8.66, 0.8),
            capture(&map0, &s, -3.0, 4.0, 25.0, 0.2),
            capture(&map0, &s, 0.0, -9.0, 4.0, 0.5),
        ];
        let fused = |threads: usize| {
            let mut map = map0.clone().with_threads(threads);
            for f in &frames {
                map.fuse(f).unwrap();
            }
            (map.mean.clone(), map.covariance().to_vec())
        };
        let one = fused(1);
        assert_ne!(one.1, map0.clone().covariance().to_vec());
        for threads in [2, 3, 0] {
            assert!(fused(threads) == one, "{threads} threads");
        }
    }

    #[test]
    fn covariance_prediction_equals_fusion_covariance() {
        let (map0, s) = paper_map();
        let batch = capture(&map0, &s, -2.0, 5.0, 12.0, 0.9);
        let mut fused = map0.clone();
        fused.fuse(&batch).unwrap();
        let mut predicted = map0.clone();
        let obs: Vec<(Block, f64)> = batch.iter().map(|m| (m.block, m.variance)).collect();
        predicted.predict_covariance(&obs).unwrap();
        assert_eq!(predicted.covariance(), fused.covariance());
        assert_eq!(predicted.mean, map0.mean);
    }

    #[test]
    fn stays_symmetric_and_positive_definite_after_1000_random_updates() {
        let grid = Grid::new(12, 12, 1.0, 0.0, 0.0);
        let k = Kernel::new(KernelKind::Matern32, 2.0, 1.8);
        let p = prior_covariance(&grid, &k, 2.0, None, Par::Seq).unwrap();
        let mut map = GaussianMap::new(grid, 0.5, p);
        let s = SensorModel {
            noise_a: 0.05,
            noise_b_per_m: 0.2,
            fov_x_deg: 60.0,
            fov_y_deg: 60.0,
            envelopes: vec![(5.0, 2), (9.0, 3)],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        for _ in 0..1000 {
            let (x, y, h) = (
                rng.random_range(-1.0..12.0),
                rng.random_range(-1.0..12.0),
                rng.random_range(0.5..12.0),
            );
            let batch: Vec<Measurement> = s
                .capture_blocks(&grid, x, y, h)
                .into_iter()
                .map(|block| Measurement {
                    block,
                    value: rng.random(),
                    variance: s.variance(h),
                })
                .collect();
            map.fuse(&batch).unwrap();
        }
        let n = map.cells();
        let mut copy = vec![0.0; n * n];
        map.covariance_into(&mut copy);
        let cov = map.covariance();
        assert_eq!(cov, &copy[..]);
        for i in 0..n {
            assert!(cov[i * n + i] > 0.0);
            for j in 0..n {
                assert_eq!(cov[i * n + j], cov[j * n + i]);
            }
        }
        assert!(
            MatRef::from_column_major_slice(cov, n, n)
                .llt(Side::Lower)
                .is_ok()
        );
        assert!(map.mean.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn bad_measurements_are_refused_and_nothing_changes() {
        let (mut map, s) = paper_map();
        let good = capture(&map, &s, 0.0, 0.0, 5.0, 0.5);
        map.fuse(&good).unwrap();
        let before = (
            map.mean.clone(),
            map.covariance().to_vec(),
            map.frames_fused,
        );
        let mut bad = good.clone();
        bad[3].value = f64::NAN;
        assert!(matches!(
            map.fuse(&bad),
            Err(FusionError::BadValue { index: 3, .. })
        ));
        let mut neg = good.clone();
        neg[1].variance = -0.1;
        assert!(matches!(
            map.fuse(&neg),
            Err(FusionError::BadVariance { index: 1, .. })
        ));
        let mut out = good.clone();
        out[0].block.col = 40;
        assert!(matches!(
            map.fuse(&out),
            Err(FusionError::BlockOutOfRange { index: 0, .. })
        ));
        assert_eq!(map.mean, before.0);
        assert_eq!(map.covariance(), &before.1[..]);
        assert_eq!(map.frames_fused, before.2);
    }

    #[test]
    fn mirror_copies_lower_onto_upper() {
        let n = 130;
        let mut a: Vec<f64> = (0..n * n).map(|k| k as f64).collect();
        mirror_lower(&mut a, n);
        for j in 0..n {
            for i in 0..n {
                let lower = if i >= j { i + j * n } else { j + i * n };
                assert_eq!(a[i + j * n], lower as f64);
            }
        }
    }
}
