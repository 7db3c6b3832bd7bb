//! The trace kernel of the fast gain: tr(S^-1 C) by block elimination, the scalar types it runs
//! in, and the reused buffers of one evaluation.

use super::*;

/// The scalar type the gain is computed in. f64 is exact to rounding; f32 halves memory traffic
/// and runs the M x M factorisation about 2.4 times faster (measured at M = 1000), with a
/// relative error of the gain around 1e-6, far below what separates candidate plans.
pub trait GainScalar:
    faer::traits::RealField
    + Copy
    + std::ops::Add<Output = Self>
    + std::ops::AddAssign
    + std::ops::Mul<Output = Self>
    + std::ops::MulAssign
    + Send
    + Sync
{
    fn of(x: f64) -> Self;
    fn to_f64(self) -> f64;
    /// Runs `f` with an idle [`Scratch`] for this type.
    fn with_scratch<R>(f: impl FnOnce(&mut Scratch<Self>) -> R) -> R;
}

impl GainScalar for f64 {
    fn of(x: f64) -> Self {
        x
    }
    fn to_f64(self) -> f64 {
        self
    }
    fn with_scratch<R>(f: impl FnOnce(&mut Scratch<Self>) -> R) -> R {
        static POOL: ScratchPool<f64> = ScratchPool::new();
        POOL.with(f)
    }
}

impl GainScalar for f32 {
    fn of(x: f64) -> Self {
        x as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn with_scratch<R>(f: impl FnOnce(&mut Scratch<Self>) -> R) -> R {
        static POOL: ScratchPool<f32> = ScratchPool::new();
        POOL.with(f)
    }
}

/// Columns eliminated per step of [`trace_of_solve`]: wide enough that the rank-k updates run
/// near the matrix-product rate, narrow enough that the step's own small solves stay cheap.
pub(super) const STEP: usize = 64;

/// tr(S^-1 C) for S = (lower of) H' P H'^T plus the rows' noise and C symmetric, both in the
/// scratch's lower triangles (both are overwritten).
///
/// Block elimination: with S = [S11 S12; S21 S22], L11 L11^T = S11 and L21 = S21 L11^-T,
/// tr(S^-1 C) = tr(L11^-1 C11 L11^-T) + tr(T^-1 C~), where T = S22 - L21 L21^T is the Schur
/// complement and C~ = C22 - (L21 W + W^T L21^T), W = L11^-1 C12 - Z L21^T / 2 and
/// Z = L11^-1 C11 L11^-T; then the same on (T, C~). About m^3 flops, as for forming S^-1, but
/// nearly all of them in rank-64 updates of lower triangles, which faer runs half as fast again
/// as its triangular inverse and triangular product; nothing is allocated.
pub(super) fn trace_of_solve<T: GainScalar>(
    scratch: &mut Scratch<T>,
    rows: &[(Block, f64)],
) -> f64 {
    use faer::linalg::matmul::matmul;
    use faer::linalg::matmul::triangular::{BlockStructure, matmul as lower_matmul};
    use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
    use faer::reborrow::{Reborrow, ReborrowMut};
    let m = rows.len();
    let Scratch { s, c, x, stack, .. } = scratch;
    let (s, c) = (&mut s[..m * m], &mut c[..m * m]);
    for (j, (_, info)) in rows.iter().enumerate() {
        s[j + j * m] += T::of(1.0 / info);
    }
    let mut sm = MatMut::from_column_major_slice_mut(s, m, m);
    let mut cm = MatMut::from_column_major_slice_mut(c, m, m);
    let mut gain = 0.0;
    let mut k0 = 0;
    while k0 < m {
        let b = STEP.min(m - k0);
        let rest = m - k0;
        let (s11, _, mut s21, mut s22) = sm
            .rb_mut()
            .submatrix_mut(k0, k0, rest, rest)
            .split_at_mut(b, b);
        let (c11, _, mut c21, mut c22) = cm
            .rb_mut()
            .submatrix_mut(k0, k0, rest, rest)
            .split_at_mut(b, b);
        let mut l11 = s11;
        if faer::linalg::cholesky::llt::factor::cholesky_in_place(
            l11.rb_mut(),
            Default::default(),
            Par::Seq,
            MemStack::new(stack),
            Default::default(),
        )
        .is_err()
        {
            return f64::NAN;
        }
        let l11 = l11.rb();
        // Z = L11^-1 C11 L11^-T, from C11's lower triangle made whole.
        let mut z = MatMut::from_column_major_slice_mut(&mut x[..b * b], b, b);
        for j in 0..b {
            for i in j..b {
                let v = c11[(i, j)];
                z[(i, j)] = v;
                z[(j, i)] = v;
            }
        }
        solve_lower_triangular_in_place(l11, z.rb_mut(), Par::Seq);
        solve_lower_triangular_in_place(l11, z.rb_mut().transpose_mut(), Par::Seq);
        for j in 0..b {
            gain += z[(j, j)].to_f64();
        }
        if b == rest {
            break;
        }
        // L21 = S21 L11^-T, then C21 := W^T = C21 L11^-T - L21 Z / 2.
        solve_lower_triangular_in_place(l11, s21.rb_mut().transpose_mut(), Par::Seq);
        solve_lower_triangular_in_place(l11, c21.rb_mut().transpose_mut(), Par::Seq);
        matmul(
            c21.rb_mut(),
            Accum::Add,
            s21.rb(),
            z.rb(),
            T::of(-0.5),
            Par::Seq,
        );
        let (l21, w_t) = (s21.rb(), c21.rb());
        lower_matmul(
            s22.rb_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            l21,
            BlockStructure::Rectangular,
            l21.transpose(),
            BlockStructure::Rectangular,
            T::of(-1.0),
            Par::Seq,
        );
        for (lhs, rhs) in [(l21, w_t), (w_t, l21)] {
            lower_matmul(
                c22.rb_mut(),
                BlockStructure::TriangularLower,
                Accum::Add,
                lhs,
                BlockStructure::Rectangular,
                rhs.transpose(),
                BlockStructure::Rectangular,
                T::of(-1.0),
                Par::Seq,
            );
        }
        k0 += b;
    }
    gain
}

/// Adds the rows' noise (1 / information) to the lower triangle of H' P H'^T held in `s` and
/// factorises S = L L^T; None when S is not positive definite.
pub(super) fn factor_innovation<T: GainScalar>(
    s: &mut [T],
    rows: &[(Block, f64)],
) -> Option<faer::linalg::solvers::Llt<T>> {
    let m = rows.len();
    for (j, (_, info)) in rows.iter().enumerate() {
        s[j + j * m] += T::of(1.0 / info);
    }
    MatRef::from_column_major_slice(s, m, m)
        .llt(Side::Lower)
        .ok()
}

/// One evaluation's buffers for the gathered gain, grown to the largest evaluation they have
/// seen and reused: an evaluation neither allocates nor zeroes its m x m matrices (page faults
/// and memset were a tenth of an evaluation before).
pub struct Scratch<T> {
    pub(super) s: Vec<T>,
    pub(super) c: Vec<T>,
    pub(super) x: Vec<T>,
    pub(super) t: Vec<[T; 2]>,
    /// Workspace of the Cholesky factorisation of one diagonal block.
    pub(super) stack: MemBuffer,
}

impl<T: GainScalar> Scratch<T> {
    pub(super) fn new() -> Self {
        Self {
            s: Vec::new(),
            c: Vec::new(),
            x: Vec::new(),
            t: Vec::new(),
            stack: MemBuffer::new(
                faer::linalg::cholesky::llt::factor::cholesky_in_place_scratch::<T>(
                    STEP,
                    Par::Seq,
                    Default::default(),
                ),
            ),
        }
    }

    pub(super) fn reserve(&mut self, m: usize, covered: usize) {
        for (v, len) in [
            (&mut self.s, m * m),
            (&mut self.c, m * m),
            (&mut self.x, STEP * STEP),
        ] {
            if v.len() < len {
                v.resize(len, T::of(0.0));
            }
        }
        if self.t.len() < covered {
            self.t.resize(covered, [T::of(0.0); 2]);
        }
        // Debug builds poison what an evaluation must overwrite before reading, so a read of a
        // stale entry (the upper triangles are never written) turns the tests' gains into NaN.
        if cfg!(debug_assertions) {
            for v in [&mut self.s, &mut self.c, &mut self.x] {
                v.fill(T::of(f64::NAN));
            }
            self.t.fill([T::of(f64::NAN); 2]);
        }
    }
}

/// Idle [`Scratch`]es, one per evaluation running at once. A pool rather than thread-locals: the
/// planner's workers are scoped threads that live for one CMA-ES generation, and fresh buffers
/// each generation cost page faults on every m x m matrix again.
pub(super) struct ScratchPool<T>(std::sync::Mutex<Vec<Scratch<T>>>);

impl<T: GainScalar> ScratchPool<T> {
    pub(super) const fn new() -> Self {
        Self(std::sync::Mutex::new(Vec::new()))
    }

    pub(super) fn with<R>(&self, f: impl FnOnce(&mut Scratch<T>) -> R) -> R {
        // A poisoned pool (a panic mid-evaluation elsewhere) only costs fresh buffers.
        let taken = self.0.lock().ok().and_then(|mut p| p.pop());
        let mut scratch = taken.unwrap_or_else(Scratch::new);
        let r = f(&mut scratch);
        if let Ok(mut p) = self.0.lock() {
            p.push(scratch);
        }
        r
    }
}
