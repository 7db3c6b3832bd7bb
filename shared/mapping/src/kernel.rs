//! Stationary isotropic covariance functions and the GP prior covariance of Eq. (gp_cov).

use crate::grid::Grid;
use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, MatRef, Par, Side};
use terrain_config::{GpConfig, KernelKind};

/// Isotropic kernel with its hyperparameters in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kernel {
    pub kind: KernelKind,
    pub length_scale_m: f64,
    pub signal_variance: f64,
}

impl Kernel {
    pub fn new(kind: KernelKind, length_scale_m: f64, signal_variance: f64) -> Self {
        Self {
            kind,
            length_scale_m,
            signal_variance,
        }
    }

    pub fn from_config(c: &GpConfig) -> Self {
        Self::new(c.kernel, c.length_scale_m, c.signal_variance)
    }

    /// k(d) for a distance d in metres.
    #[inline]
    pub fn eval(&self, d: f64) -> f64 {
        let r = d / self.length_scale_m;
        self.signal_variance
            * match self.kind {
                KernelKind::Matern32 => {
                    let a = 3f64.sqrt() * r;
                    (1.0 + a) * (-a).exp()
                }
                KernelKind::Matern52 => {
                    let a = 5f64.sqrt() * r;
                    (1.0 + a + a * a / 3.0) * (-a).exp()
                }
                KernelKind::SquaredExponential => (-0.5 * r * r).exp(),
            }
    }

    /// d k / d(log l) at distance d, used by hyperparameter training.
    #[inline]
    pub fn dlog_length_scale(&self, d: f64) -> f64 {
        let r = d / self.length_scale_m;
        self.signal_variance
            * match self.kind {
                KernelKind::Matern32 => {
                    let a = 3f64.sqrt() * r;
                    a * a * (-a).exp()
                }
                KernelKind::Matern52 => {
                    let a = 5f64.sqrt() * r;
                    a * a * (1.0 + a) / 3.0 * (-a).exp()
                }
                KernelKind::SquaredExponential => r * r * (-0.5 * r * r).exp(),
            }
    }

    /// Gram matrix between two point sets (column-major, `a.len()` x `b.len()`).
    pub fn gram(&self, a: &[(f64, f64)], b: &[(f64, f64)]) -> Mat<f64> {
        Mat::from_fn(a.len(), b.len(), |i, j| {
            let (dx, dy) = (a[i].0 - b[j].0, a[i].1 - b[j].1);
            self.eval((dx * dx + dy * dy).sqrt())
        })
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PriorError {
    #[error(
        "K + sigma_n^2 I is not positive definite (pivot {index}); check the GP hyperparameters"
    )]
    NotPositiveDefinite { index: usize },
    #[error(
        "mapping.representation = \"tiled\": this command needs the dense map; mission, sim, survey and replay run on a tiled one"
    )]
    NotDense,
}

/// The prior covariance P of Eq. (gp_cov) over the map's cells, as an n x n symmetric matrix
/// stored densely (row-major and column-major coincide).
///
/// With X* = X it uses the identity K - K (K + s I)^-1 K = s I - s^2 (K + s I)^-1, one Cholesky
/// factorisation and one inverse instead of a solve plus a product. With a training grid of another
/// resolution (the paper's footnote) it evaluates Eq. (gp_cov) in full.
pub fn prior_covariance(
    grid: &Grid,
    kernel: &Kernel,
    noise_variance: f64,
    training_resolution_m: Option<f64>,
    par: Par,
) -> Result<Vec<f64>, PriorError> {
    let pred = grid.centres();
    let n = pred.len();
    let mut p = vec![0.0; n * n];
    match training_resolution_m {
        None => {
            let mut a = kernel.gram(&pred, &pred);
            for i in 0..n {
                a[(i, i)] += noise_variance;
            }
            let llt = a.llt(Side::Lower).map_err(
                |faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }| {
                    PriorError::NotPositiveDefinite { index }
                },
            )?;
            let inv = llt.inverse();
            let s2 = noise_variance * noise_variance;
            for j in 0..n {
                for i in j..n {
                    let v = -s2 * inv[(i, j)] + if i == j { noise_variance } else { 0.0 };
                    p[i + j * n] = v;
                    p[j + i * n] = v;
                }
            }
        }
        Some(res) => {
            let train = training_grid(grid, res).centres();
            let mut a = kernel.gram(&train, &train);
            for i in 0..train.len() {
                a[(i, i)] += noise_variance;
            }
            let llt = a.llt(Side::Lower).map_err(
                |faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }| {
                    PriorError::NotPositiveDefinite { index }
                },
            )?;
            // V = L^-1 K(X, X*); P = K(X*, X*) - V^T V.
            let mut v = kernel.gram(&train, &pred);
            faer::linalg::triangular_solve::solve_lower_triangular_in_place(
                llt.L(),
                v.as_mut(),
                par,
            );
            let kss = kernel.gram(&pred, &pred);
            let mut out = MatRef::from_column_major_slice(&p, n, n).to_owned();
            faer::linalg::matmul::matmul(
                out.as_mut(),
                faer::Accum::Replace,
                v.transpose(),
                v.as_ref(),
                -1.0,
                par,
            );
            for j in 0..n {
                for i in j..n {
                    let x = kss[(i, j)] + out[(i, j)];
                    p[i + j * n] = x;
                    p[j + i * n] = x;
                }
            }
        }
    }
    Ok(p)
}

/// A grid over the same extent as `grid` with another resolution, its cell centres inset by half
/// a cell from the extent's edges.
pub fn training_grid(grid: &Grid, resolution_m: f64) -> Grid {
    let (x0, x1, y0, y1) = grid.extent();
    let cols = (((x1 - x0) / resolution_m).round() as usize).max(1);
    let rows = (((y1 - y0) / resolution_m).round() as usize).max(1);
    Grid::new(
        rows,
        cols,
        resolution_m,
        x0 + 0.5 * resolution_m,
        y0 + 0.5 * resolution_m,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_kernel() -> Kernel {
        Kernel::new(KernelKind::Matern32, 1.3f64.exp() * 0.75, 0.6f64.exp())
    }

    #[test]
    fn kernel_values() {
        let k = paper_kernel();
        assert!((k.eval(0.0) - 0.6f64.exp()).abs() < 1e-15);
        let l = k.length_scale_m;
        let want = 0.6f64.exp() * (1.0 + 3f64.sqrt()) * (-(3f64.sqrt())).exp();
        assert!((k.eval(l) - want).abs() < 1e-14);
        let se = Kernel::new(KernelKind::SquaredExponential, 2.0, 1.0);
        assert!((se.eval(2.0) - (-0.5f64).exp()).abs() < 1e-15);
        let m52 = Kernel::new(KernelKind::Matern52, 1.0, 1.0);
        let a = 5f64.sqrt();
        assert!((m52.eval(1.0) - (1.0 + a + 5.0 / 3.0) * (-a).exp()).abs() < 1e-15);
    }

    #[test]
    fn length_scale_derivative_matches_finite_difference() {
        for kind in [
            KernelKind::Matern32,
            KernelKind::Matern52,
            KernelKind::SquaredExponential,
        ] {
            for d in [0.0, 0.3, 1.0, 2.5, 7.0] {
                let k = Kernel::new(kind, 1.7, 1.3);
                let h: f64 = 1e-6;
                let up = Kernel::new(kind, 1.7 * h.exp(), 1.3).eval(d);
                let dn = Kernel::new(kind, 1.7 * (-h).exp(), 1.3).eval(d);
                let fd = (up - dn) / (2.0 * h);
                assert!(
                    (fd - k.dlog_length_scale(d)).abs() < 1e-7,
                    "{kind:?} d={d}: {fd} vs {}",
                    k.dlog_length_scale(d)
                );
            }
        }
    }

    #[test]
    fn paper_prior_trace_matches_authors() {
        let grid = Grid::new(40, 40, 0.75, -14.25, -14.25);
        let p = prior_covariance(&grid, &paper_kernel(), 0.7f64.exp(), None, Par::Seq).unwrap();
        let n = grid.cells();
        let diag: Vec<f64> = (0..n).map(|i| p[i * n + i]).collect();
        let trace: f64 = diag.iter().sum();
        assert!((trace - 387.3199).abs() < 1e-3, "Tr(P0) = {trace}");
        let min = diag.iter().cloned().fold(f64::INFINITY, f64::min);
        let max = diag.iter().cloned().fold(0.0, f64::max);
        assert!((min - 0.2315).abs() < 1e-4, "min {min}");
        assert!((max - 0.4562).abs() < 1e-4, "max {max}");
        for i in 0..n {
            for j in 0..n {
                assert_eq!(p[i * n + j], p[j * n + i]);
            }
        }
    }

    #[test]
    fn shortcut_equals_full_regression_equation() {
        // Same training and prediction grid through the general path must equal the shortcut.
        let grid = Grid::new(9, 7, 0.75, 0.0, 0.0);
        let k = paper_kernel();
        let fast = prior_covariance(&grid, &k, 0.7f64.exp(), None, Par::Seq).unwrap();
        let full = prior_covariance(&grid, &k, 0.7f64.exp(), Some(0.75), Par::Seq).unwrap();
        let err = fast
            .iter()
            .zip(&full)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-12, "max difference {err}");
    }

    #[test]
    fn coarser_training_grid_gives_a_valid_prior() {
        let grid = Grid::new(12, 12, 0.5, 0.0, 0.0);
        let tg = training_grid(&grid, 1.0);
        assert_eq!((tg.rows, tg.cols), (6, 6));
        let p =
            prior_covariance(&grid, &paper_kernel(), 0.7f64.exp(), Some(1.0), Par::Seq).unwrap();
        let n = grid.cells();
        let m = MatRef::from_column_major_slice(&p, n, n);
        for i in 0..n {
            assert!(m[(i, i)] > 0.0 && m[(i, i)] <= 0.6f64.exp() + 1e-12);
        }
        assert!(m.llt(Side::Lower).is_ok());
    }
}
