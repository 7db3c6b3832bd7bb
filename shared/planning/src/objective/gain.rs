//! The gather of the fast gain: the snapshot prepared per replan (P and Q = P D_I P, and their
//! box sums for a coarse sensor factor), the rows of H' and the entries of H' P H'^T and
//! H' Q H'^T they read.

use super::*;

/// One covariance P made ready for the fast gain, by method and precision.
pub(super) enum Prepared {
    Gram64(Gram<f64>),
    Gram32(Gram<f32>),
    Direct64(Vec<f64>),
    Direct32(Vec<f32>),
}

/// P and Q = P D_I P interleaved entry by entry, so one gather reads both, and their box sums
/// for the sensor's coarse factor (see [`Boxes`]).
pub(super) struct Gram<T> {
    pub(super) pq: Vec<[T; 2]>,
    pub(super) boxes: Option<Boxes<T>>,
}

/// For the coarse factor f, with B the operator that sums the f x f block anchored at a cell:
/// X B^T and B X B^T for X = P and Q (interleaved as in [`Gram`]), both with their columns (the
/// anchors) in `phase` order. An entry of H' X H'^T between two full f x f rows is then one read
/// of B X B^T, and between a full row and a cell one read of X B^T, instead of f^4 or f^2 reads of
/// X. The gather is bound by memory traffic, and on the paper preset this cuts it about fourfold.
/// Built only when the sensor has one coarse factor and the two matrices fit in
/// [`Boxes::MAX_BYTES`].
pub(super) struct Boxes<T> {
    pub(super) f: usize,
    /// Row r of X B^T (the f x f box sums of X's row r), at anchors in `phase` order.
    pub(super) xb: Vec<[T; 2]>,
    /// B X B^T, each column's entries in `phase` order.
    pub(super) bxb: Vec<[T; 2]>,
    /// A cell's place when cells are grouped by (row mod f, col mod f), row-major within a group:
    /// one capture's blocks all share a phase, so its anchors sit side by side in this order and
    /// a row of X B^T or a column of B X B^T is read as one stream rather than one cache line per
    /// block.
    pub(super) phase: Vec<usize>,
}

impl<T> Boxes<T> {
    /// Memory the two box-summed matrices may take (about 41 MB in f32 on the paper's n = 1600).
    pub(super) const MAX_BYTES: usize = 256 << 20;
}

impl Prepared {
    pub(super) fn new(cov: Vec<f64>, setup: &PrepareSetup<'_>) -> Self {
        match (setup.method, setup.precision) {
            (GainMethod::Gram, Precision::F64) => Self::Gram64(Gram::new(cov, setup)),
            (GainMethod::Gram, Precision::F32) => Self::Gram32(Gram::new(cov, setup)),
            (GainMethod::Direct, Precision::F64) => Self::Direct64(cov),
            (GainMethod::Direct, Precision::F32) => {
                Self::Direct32(cov.into_iter().map(|v| v as f32).collect())
            }
        }
    }

    pub(super) fn gain(&self, grid: &Grid, interesting: &[usize], obs: &[(Block, f64)]) -> f64 {
        match self {
            Self::Gram64(g) => batch_gain_gram(grid, g, interesting, obs),
            Self::Gram32(g) => batch_gain_gram(grid, g, interesting, obs),
            Self::Direct64(p) => batch_gain(grid, p, interesting, obs),
            Self::Direct32(p) => batch_gain(grid, p, interesting, obs),
        }
    }
}

/// What [`Prepared::new`] needs besides the covariance.
pub(super) struct PrepareSetup<'a> {
    pub(super) grid: &'a Grid,
    pub(super) interesting: &'a [usize],
    pub(super) method: GainMethod,
    pub(super) precision: Precision,
    /// Coarse downsampling factors of the sensor (> 1).
    pub(super) factors: Vec<usize>,
    pub(super) threads: usize,
}

impl<T: GainScalar> Gram<T> {
    pub(super) fn new(cov: Vec<f64>, setup: &PrepareSetup<'_>) -> Self {
        let grid = setup.grid;
        let n = grid.cells();
        let q = gram(&cov, n, setup.interesting, setup.threads);
        let fits = 2 * n * n * std::mem::size_of::<[T; 2]>() <= Boxes::<T>::MAX_BYTES;
        let boxes = match setup.factors[..] {
            [f] if fits && f <= grid.rows && f <= grid.cols => {
                Some(Boxes::new(grid, &cov, &q, f, setup.threads))
            }
            _ => None,
        };
        let mut pq = vec![[T::of(0.0); 2]; n * n];
        for ((d, p), q) in pq.iter_mut().zip(cov).zip(q) {
            *d = [T::of(p), T::of(q)];
        }
        Self { pq, boxes }
    }
}

impl<T: GainScalar> Boxes<T> {
    /// Summed in f64, then rounded to T, a row at a time on `threads`. Entries whose block
    /// would leave the map stay zero: no row of H' is such a block.
    pub(super) fn new(grid: &Grid, p: &[f64], q: &[f64], f: usize, threads: usize) -> Self {
        let n = grid.cells();
        let cols = grid.cols;
        let fits = |a: usize| a / cols + f <= grid.rows && a % cols + f <= cols;
        let anchors: Vec<usize> = (0..n).filter(|&a| fits(a)).collect();
        let block = |a: usize| (0..f).flat_map(move |dr| (0..f).map(move |dc| a + dr * cols + dc));
        let mut phase = vec![0; n];
        let mut next = 0;
        for pr in 0..f {
            for pc in 0..f {
                for r in (pr..grid.rows).step_by(f) {
                    for c in (pc..cols).step_by(f) {
                        phase[r * cols + c] = next;
                        next += 1;
                    }
                }
            }
        }
        let mut xb = vec![[T::of(0.0); 2]; n * n];
        let mut bxb = vec![[T::of(0.0); 2]; n * n];
        let rows: Vec<_> = xb
            .chunks_mut(n)
            .zip(bxb.chunks_mut(n))
            .enumerate()
            .collect();
        terrain_optim::parallel::for_each(threads, rows, |(r, (xb, bxb))| {
            // Row r of X B^T: box sums along X's row r (X is symmetric: also column r of B X).
            let (pr, qr) = (&p[r * n..(r + 1) * n], &q[r * n..(r + 1) * n]);
            for &a in &anchors {
                let v = block(a).fold([0.0; 2], |acc, b| [acc[0] + pr[b], acc[1] + qr[b]]);
                xb[phase[a]] = [T::of(v[0]), T::of(v[1])];
            }
            // Column r of B X B^T, for an anchor r: X's columns summed over block r, then boxed.
            if fits(r) {
                let mut col = vec![[0.0f64; 2]; n];
                for b in block(r) {
                    let (pb, qb) = (&p[b * n..(b + 1) * n], &q[b * n..(b + 1) * n]);
                    for ((d, x), y) in col.iter_mut().zip(pb).zip(qb) {
                        d[0] += x;
                        d[1] += y;
                    }
                }
                for &a in &anchors {
                    let v =
                        block(a).fold([0.0; 2], |acc, b| [acc[0] + col[b][0], acc[1] + col[b][1]]);
                    bxb[phase[a]] = [T::of(v[0]), T::of(v[1])];
                }
            }
        });
        Self { f, xb, bxb, phase }
    }

    /// The order [`Boxes::gather_lower`] wants its rows in: by class, full rows last and by
    /// phase.
    pub(super) fn order(&self, grid: &Grid, b: &Block) -> (u8, usize, Block) {
        let class = self.class(b);
        let key = if class == 2 {
            self.phase[b.row * grid.cols + b.col]
        } else {
            0
        };
        (class, key, *b)
    }

    /// 0: a block clipped at a footprint's edge, 1: a single cell, 2: a full f x f row.
    pub(super) fn class(&self, b: &Block) -> u8 {
        if b.rows == self.f && b.cols == self.f {
            2
        } else if b.rows == 1 && b.cols == 1 {
            1
        } else {
            0
        }
    }

    /// The lower triangles of H' P H'^T into `s` and of H' Q H'^T into `c` (column-major m x m),
    /// for rows in [`Boxes::order`]. Every entry below a full row is one read per cell of the
    /// column's row, streamed along a row of X B^T or a column of B X B^T; entries against a
    /// single cell are one read of X per cell, along X's rows; only entries between two clipped
    /// rows sum over both rows' cells.
    pub(super) fn gather_lower(
        &self,
        grid: &Grid,
        pq: &[[T; 2]],
        rows: &[(Block, f64)],
        s: &mut [T],
        c: &mut [T],
    ) {
        let n = grid.cells();
        let m = rows.len();
        let partial = rows.partition_point(|r| self.class(&r.0) < 2);
        let key: Vec<usize> = rows[partial..]
            .iter()
            .map(|(b, _)| self.phase[b.row * grid.cols + b.col])
            .collect();
        // Single cells follow the clipped rows; below the coarse envelope they are most rows.
        let clipped = rows[..partial].partition_point(|r| self.class(&r.0) == 0);
        let clipped_cells: Vec<Vec<usize>> = rows[..clipped]
            .iter()
            .map(|(b, _)| b.indices(grid).collect())
            .collect();
        let single: Vec<usize> = rows[clipped..partial]
            .iter()
            .map(|(b, _)| b.row * grid.cols + b.col)
            .collect();
        let cells = |j: usize| -> &[usize] {
            match clipped_cells.get(j) {
                Some(c) => c,
                None => std::slice::from_ref(&single[j - clipped]),
            }
        };
        let weight = |j: usize| T::of(1.0 / rows[j].0.cells() as f64);
        let sum_pair = |a: [T; 2], b: [T; 2]| [a[0] + b[0], a[1] + b[1]];
        let mut acc = vec![[T::of(0.0); 2]; m - partial];
        let mut acc1 = vec![[T::of(0.0); 2]; partial - clipped];
        for j in 0..partial {
            let wj = weight(j);
            let (sj, cj) = (&mut s[j * m..(j + 1) * m], &mut c[j * m..(j + 1) * m]);
            for i in j..clipped {
                let v = cells(j).iter().fold([T::of(0.0); 2], |a, &b| {
                    let x = &pq[b * n..(b + 1) * n];
                    cells(i).iter().fold(a, |a, &d| sum_pair(a, x[d]))
                });
                let w = wj * weight(i);
                sj[i] = w * v[0];
                cj[i] = w * v[1];
            }
            // Against single cells: one read of X per cell of row j, along X's rows.
            let i0 = j.max(clipped);
            let (acc1, at) = (&mut acc1[i0 - clipped..], &single[i0 - clipped..]);
            acc1.fill([T::of(0.0); 2]);
            for &b in cells(j) {
                let x = &pq[b * n..(b + 1) * n];
                for (d, &a) in acc1.iter_mut().zip(at) {
                    *d = sum_pair(*d, x[a]);
                }
            }
            for ((d, e), v) in sj[i0..partial]
                .iter_mut()
                .zip(&mut cj[i0..partial])
                .zip(acc1.iter())
            {
                *d = wj * v[0];
                *e = wj * v[1];
            }
            acc.fill([T::of(0.0); 2]);
            for &b in cells(j) {
                let xb = &self.xb[b * n..(b + 1) * n];
                for (d, &k) in acc.iter_mut().zip(&key) {
                    *d = sum_pair(*d, xb[k]);
                }
            }
            let w = wj * T::of(1.0 / (self.f * self.f) as f64);
            for ((d, e), v) in sj[partial..].iter_mut().zip(&mut cj[partial..]).zip(&acc) {
                *d = w * v[0];
                *e = w * v[1];
            }
        }
        let w = T::of(1.0 / (self.f * self.f * self.f * self.f) as f64);
        for j in partial..m {
            let a = rows[j].0.row * grid.cols + rows[j].0.col;
            let bxb = &self.bxb[a * n..(a + 1) * n];
            let (sj, cj) = (&mut s[j * m..(j + 1) * m], &mut c[j * m..(j + 1) * m]);
            for ((d, e), &k) in sj[j..]
                .iter_mut()
                .zip(&mut cj[j..])
                .zip(&key[j - partial..])
            {
                let v = bxb[k];
                *d = w * v[0];
                *e = w * v[1];
            }
        }
    }
}

/// Merges identical blocks (information adds): the unique rows of H' and their information.
pub(super) fn merge_rows(obs: &[(Block, f64)]) -> Vec<(Block, f64)> {
    let mut items: Vec<(Block, f64)> = obs.iter().map(|&(b, r)| (b, 1.0 / r)).collect();
    items.sort_unstable_by_key(|a| a.0);
    let mut rows: Vec<(Block, f64)> = Vec::with_capacity(items.len());
    for (b, info) in items {
        match rows.last_mut() {
            Some(last) if last.0 == b => last.1 += info,
            _ => rows.push((b, info)),
        }
    }
    rows
}

/// The tr_I reduction of one batch update of `cov` with these observations (any order, duplicates
/// merged exactly), as ||L^-1 F^T||_F^2 with S = L L^T and F the interesting rows of P H'^T.
pub fn batch_gain<T: GainScalar>(
    grid: &Grid,
    cov: &[T],
    interesting: &[usize],
    obs: &[(Block, f64)],
) -> f64 {
    let n = grid.cells();
    let rows = merge_rows(obs);
    let m = rows.len();
    if m == 0 || interesting.is_empty() {
        return 0.0;
    }
    let h = BlockRows::<T>::new(grid, &rows);
    let mut s = vec![T::of(0.0); m * m];
    let mut t = vec![T::of(0.0); h.covered];
    h.gather_lower(&mut t, cov, |at, w, v| s[at] = w * v);
    let k = interesting.len();
    let mut f = vec![T::of(0.0); k * m];
    for j in 0..m {
        let dst = &mut f[j * k..(j + 1) * k];
        for &b in h.cells(j) {
            let col = &cov[b * n..(b + 1) * n];
            for (d, &i) in dst.iter_mut().zip(interesting) {
                *d += col[i];
            }
        }
        for d in dst.iter_mut() {
            *d *= h.weights[j];
        }
    }
    // tr(S^-1 F^T F) = ||L^-1 F^T||_F^2: one triangular solve with k right-hand sides (k m^2 / 2)
    // instead of forming F^T F (k m^2) and inverting S (m^3 / 3).
    let Some(llt) = factor_innovation(&mut s, &rows) else {
        return f64::NAN;
    };
    let mut ft = MatRef::from_column_major_slice(&f, k, m)
        .transpose()
        .to_owned();
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(llt.L(), ft.as_mut(), Par::Seq);
    let mut gain = 0.0;
    for r in 0..k {
        let col = ft.col(r).try_as_col_major().expect("contiguous column");
        let mut acc = T::of(0.0);
        for v in col.as_slice() {
            acc += *v * *v;
        }
        gain += acc.to_f64();
    }
    gain
}

/// As [`batch_gain`], with C = H' Q H'^T gathered from Q = P D_I P, stored interleaved with P.
pub(super) fn batch_gain_gram<T: GainScalar>(
    grid: &Grid,
    gram: &Gram<T>,
    interesting: &[usize],
    obs: &[(Block, f64)],
) -> f64 {
    let rows = merge_rows(obs);
    let m = rows.len();
    if m == 0 || interesting.is_empty() {
        return 0.0;
    }
    T::with_scratch(|scratch| match &gram.boxes {
        Some(boxes) => {
            let mut rows = rows;
            rows.sort_unstable_by_key(|r| boxes.order(grid, &r.0));
            scratch.reserve(m, 0);
            boxes.gather_lower(grid, &gram.pq, &rows, &mut scratch.s, &mut scratch.c);
            trace_of_solve(scratch, &rows)
        }
        None => {
            let h = BlockRows::<T>::new(grid, &rows);
            scratch.reserve(m, h.covered);
            let Scratch { s, c, t, .. } = scratch;
            h.gather_lower(t, &gram.pq, |at, w, v: [T; 2]| {
                s[at] = w * v[0];
                c[at] = w * v[1];
            });
            trace_of_solve(scratch, &rows)
        }
    })
}

/// An entry of the matrices gathered: one value, or P's and Q's side by side.
pub(super) trait Lane<T>: Copy {
    fn plus(self, o: Self) -> Self;
}

impl<T: GainScalar> Lane<T> for T {
    fn plus(self, o: Self) -> Self {
        self + o
    }
}

impl<T: GainScalar> Lane<T> for [T; 2] {
    fn plus(self, o: Self) -> Self {
        [self[0] + o[0], self[1] + o[1]]
    }
}

/// The rows of H' as cell lists with their weights, and U, the sorted cells they cover.
pub(super) struct BlockRows<T> {
    /// Cells of the map.
    pub(super) n: usize,
    /// Row j's map cells are `cells[ptr[j]..ptr[j + 1]]`, ascending; `local` holds their
    /// positions in U alongside.
    pub(super) ptr: Vec<usize>,
    pub(super) cells: Vec<usize>,
    pub(super) local: Vec<usize>,
    pub(super) weights: Vec<T>,
    /// |U|, the cells covered.
    pub(super) covered: usize,
    /// U as runs of consecutive cells (start cell, length, position in U): rectangles cover runs
    /// along grid rows, so the gathers below are contiguous copies.
    pub(super) runs: Vec<(usize, usize, usize)>,
    /// The lowest position in U of any cell of rows j.. (rows are sorted by their first cell, so
    /// this is close to row j's own): the lower triangle's column j needs nothing below it.
    pub(super) from: Vec<usize>,
}

impl<T: GainScalar> BlockRows<T> {
    pub(super) fn new(grid: &Grid, rows: &[(Block, f64)]) -> Self {
        let n = grid.cells();
        let mut ptr = Vec::with_capacity(rows.len() + 1);
        ptr.push(0);
        let mut cells = Vec::new();
        let mut weights = Vec::with_capacity(rows.len());
        let mut seen = vec![false; n];
        for (b, _) in rows {
            let before = cells.len();
            cells.extend(b.indices(grid));
            for &x in &cells[before..] {
                seen[x] = true;
            }
            weights.push(T::of(1.0 / (cells.len() - before) as f64));
            ptr.push(cells.len());
        }
        let mut position = vec![usize::MAX; n];
        let mut covered = 0;
        let mut runs: Vec<(usize, usize, usize)> = Vec::new();
        for (x, _) in seen.iter().enumerate().filter(|s| *s.1) {
            position[x] = covered;
            match runs.last_mut() {
                Some((start, len, _)) if *start + *len == x => *len += 1,
                _ => runs.push((x, 1, covered)),
            }
            covered += 1;
        }
        let local: Vec<usize> = cells.iter().map(|&x| position[x]).collect();
        let mut from = vec![0; rows.len()];
        let mut low = usize::MAX;
        for j in (0..rows.len()).rev() {
            low = low.min(
                local[ptr[j]..ptr[j + 1]]
                    .iter()
                    .copied()
                    .min()
                    .unwrap_or(low),
            );
            from[j] = low;
        }
        Self {
            n,
            ptr,
            cells,
            local,
            weights,
            covered,
            runs,
            from,
        }
    }

    pub(super) fn cells(&self, j: usize) -> &[usize] {
        &self.cells[self.ptr[j]..self.ptr[j + 1]]
    }

    /// Calls `emit(i + j m, w_i w_j, sum)` for every i >= j, with sum the sum of X (n x n,
    /// symmetric) over row i's cells times row j's cells: the lower triangle of H' X H'^T
    /// (column-major m x m), reading X only at the covered rows of row j's columns, and of those
    /// only the ones the lower triangle needs. `t` holds at least |U| entries; nothing in it is
    /// read before written.
    pub(super) fn gather_lower<E: Lane<T>>(
        &self,
        t: &mut [E],
        x: &[E],
        mut emit: impl FnMut(usize, T, E),
    ) {
        let n = self.n;
        let m = self.weights.len();
        for j in 0..m {
            let p0 = self.from[j];
            // The first run reaching position p0.
            let r0 = self.runs.partition_point(|&(_, len, off)| off + len <= p0);
            let runs = &self.runs[r0..];
            let mut copy = |col: &[E], add: bool| {
                for &(start, len, off) in runs {
                    let skip = p0.saturating_sub(off);
                    let dst = &mut t[off + skip..off + len];
                    let src = &col[start + skip..start + len];
                    if add {
                        for (d, v) in dst.iter_mut().zip(src) {
                            *d = d.plus(*v);
                        }
                    } else {
                        dst.copy_from_slice(src);
                    }
                }
            };
            for (k, &b) in self.cells(j).iter().enumerate() {
                copy(&x[b * n..(b + 1) * n], k > 0);
            }
            let wj = self.weights[j];
            for i in j..m {
                let mut at = self.local[self.ptr[i]..self.ptr[i + 1]].iter();
                let first = t[*at.next().expect("a row covers a cell")];
                let sum = at.fold(first, |acc, &a| acc.plus(t[a]));
                emit(i + j * m, self.weights[i] * wj, sum);
            }
        }
    }
}

/// Q = P D_I P: column j of Q is sum over i in I of P[:, i] P[i, j]. Computed in slabs of
/// columns shared among `threads`; the slabs are fixed, so Q is the same for any thread count.
pub(super) fn gram(cov: &[f64], n: usize, interesting: &[usize], threads: usize) -> Vec<f64> {
    pub(super) const SLAB: usize = 128;
    let k = interesting.len();
    // A = P[:, I] (n x k); Q = A A^T.
    let mut a = vec![0.0; n * k];
    for (c, &i) in interesting.iter().enumerate() {
        a[c * n..(c + 1) * n].copy_from_slice(&cov[i * n..(i + 1) * n]);
    }
    let am = MatRef::from_column_major_slice(&a, n, k);
    let mut q = vec![0.0; n * n];
    let slabs: Vec<(usize, &mut [f64])> = q.chunks_mut(SLAB * n).enumerate().collect();
    // Q is symmetric: each slab computes its columns from the diagonal down (half the flops),
    // and the upper triangle is mirrored afterwards.
    terrain_optim::parallel::for_each(threads, slabs, |(s, out)| {
        let (c0, cols) = (s * SLAB, out.len() / n);
        faer::linalg::matmul::matmul(
            MatMut::from_column_major_slice_mut(out, n, cols).subrows_mut(c0, n - c0),
            Accum::Replace,
            am.subrows(c0, n - c0),
            am.subrows(c0, cols).transpose(),
            1.0,
            Par::Seq,
        );
    });
    mirror_lower(&mut q, n);
    q
}

/// Copies the strict lower triangle of column-major m x m `a` onto its upper one, in tiles so
/// both sides stay in cache.
pub(super) fn mirror_lower(a: &mut [f64], m: usize) {
    pub(super) const T: usize = 64;
    for jb in (0..m).step_by(T) {
        for ib in (jb..m).step_by(T) {
            for j in jb..(jb + T).min(m) {
                for i in ib.max(j + 1)..(ib + T).min(m) {
                    a[j + i * m] = a[i + j * m];
                }
            }
        }
    }
}
