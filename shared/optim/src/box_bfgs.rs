//! Projected BFGS for small smooth problems over a box (the GP hyperparameter fit's three log
//! parameters), with the gradient supplied by the objective.

use crate::problem::{BoundsRule, BoxProblem, OptimError};

/// Minimises `f` from `x0` over the box `[lower, upper]`, checked as for the other optimisers.
/// `f` returns the value and gradient, or None where it cannot be evaluated. `Ok(None)` if `f`
/// fails at the projected `x0`.
pub fn minimise<const N: usize>(
    f: impl Fn(&[f64; N]) -> Option<(f64, [f64; N])>,
    x0: [f64; N],
    lower: [f64; N],
    upper: [f64; N],
    stop: &Stop,
) -> Result<Option<Outcome<N>>, OptimError> {
    BoxProblem::new(&x0, &lower, &upper).validate(BoundsRule::Ordered)?;
    Ok(minimise_in_box(f, x0, lower, upper, stop))
}

/// When [`minimise`] stops.
#[derive(Debug, Clone, PartialEq)]
pub struct Stop {
    /// Iteration cap.
    pub max_iterations: usize,
    /// Absolute, on the projected gradient's largest component.
    pub gradient_tolerance: f64,
    /// Converged when an accepted step changes `f` by at most this fraction of its magnitude.
    pub relative_tolerance: f64,
}

/// Where [`minimise`] ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome<const N: usize> {
    pub x: [f64; N],
    pub f: f64,
    pub iterations: usize,
    pub evaluations: usize,
    pub converged: bool,
}

fn dot<const N: usize>(a: &[f64; N], b: &[f64; N]) -> f64 {
    a.iter().zip(b).map(|(u, v)| u * v).sum()
}

fn norm_inf<const N: usize>(a: &[f64; N]) -> f64 {
    a.iter().fold(0.0, |m, v| m.max(v.abs()))
}

fn identity<const N: usize>() -> [[f64; N]; N] {
    std::array::from_fn(|i| std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 }))
}

/// Solves B_FF d_F = -g_F on the free indices F by Cholesky (B is kept positive definite); the
/// fixed components of d are zero. None if the reduced matrix is numerically not positive definite.
fn reduced_newton_step<const N: usize>(
    b: &[[f64; N]; N],
    g: &[f64; N],
    free: &[bool; N],
) -> Option<[f64; N]> {
    let idx: Vec<usize> = (0..N).filter(|&i| free[i]).collect();
    let k = idx.len();
    let mut l = [[0.0; N]; N];
    for i in 0..k {
        for j in 0..=i {
            let s = b[idx[i]][idx[j]] - (0..j).map(|r| l[i][r] * l[j][r]).sum::<f64>();
            if i == j {
                if !s.is_finite() || s <= 0.0 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    // L w = -g_F, then L^T v = w.
    let mut w = [0.0; N];
    for i in 0..k {
        w[i] = (-g[idx[i]] - (0..i).map(|r| l[i][r] * w[r]).sum::<f64>()) / l[i][i];
    }
    let mut v = [0.0; N];
    for i in (0..k).rev() {
        v[i] = (w[i] - (i + 1..k).map(|r| l[r][i] * v[r]).sum::<f64>()) / l[i][i];
    }
    let mut d = [0.0; N];
    for (i, &j) in idx.iter().enumerate() {
        d[j] = v[i];
    }
    d.iter().all(|x| x.is_finite()).then_some(d)
}

/// Minimises `f` over the box [lo, hi] by projected BFGS with an Armijo backtracking line search
/// along the projected path. Variables on a bound whose gradient pushes outwards are held fixed
/// for the step and the direction solves the quasi-Newton system of the free ones: the reduced
/// Hessian approximation, not the reduced inverse, so coupled variables still get Newton-like
/// steps when one of them sits on a bound. `f` returns None where it cannot be evaluated (e.g. a
/// failed Cholesky); the line search treats that as too long a step. None if `f` fails at `x0`.
fn minimise_in_box<const N: usize>(
    f: impl Fn(&[f64; N]) -> Option<(f64, [f64; N])>,
    x0: [f64; N],
    lo: [f64; N],
    hi: [f64; N],
    stop: &Stop,
) -> Option<Outcome<N>> {
    const C1: f64 = 1e-4;
    let project = |x: [f64; N]| -> [f64; N] { std::array::from_fn(|i| x[i].clamp(lo[i], hi[i])) };
    let mut x = project(x0);
    let (mut fx, mut g) = f(&x)?;
    let mut evaluations = 1;
    let mut iterations = 0;
    let mut b = identity();
    // Until the first curvature pair arrives B = I has no scale: cap that step at 1 in log space.
    let mut b_scaled = false;
    let mut converged = false;

    while iterations < stop.max_iterations {
        let free: [bool; N] = std::array::from_fn(|i| {
            !((x[i] <= lo[i] && g[i] > 0.0) || (x[i] >= hi[i] && g[i] < 0.0))
        });
        let pg: [f64; N] = std::array::from_fn(|i| if free[i] { g[i] } else { 0.0 });
        if norm_inf(&pg) <= stop.gradient_tolerance {
            converged = true;
            break;
        }
        let mut d = match reduced_newton_step(&b, &pg, &free) {
            Some(d) if dot(&d, &pg) < 0.0 => d,
            _ => {
                b = identity();
                b_scaled = false;
                pg.map(|v| -v)
            }
        };
        if !b_scaled {
            let big = norm_inf(&d);
            if big > 1.0 {
                d = d.map(|v| v / big);
            }
        }
        let slope = dot(&g, &d);
        iterations += 1;

        let mut t = 1.0;
        let mut accepted = None;
        for _ in 0..60 {
            let xt = project(std::array::from_fn(|i| x[i] + t * d[i]));
            let step: [f64; N] = std::array::from_fn(|i| xt[i] - x[i]);
            if norm_inf(&step) == 0.0 {
                break;
            }
            evaluations += 1;
            match f(&xt) {
                Some((ft, gt)) if ft <= fx + C1 * dot(&g, &step) => {
                    accepted = Some((xt, step, ft, gt));
                    break;
                }
                Some((ft, _)) if ft.is_finite() => {
                    // Minimiser of the quadratic through f(0), f'(0) and f(t), kept in [t/10, t/2].
                    let curve = 2.0 * (ft - fx - slope * t);
                    let tq = if curve > 0.0 {
                        -slope * t * t / curve
                    } else {
                        0.5 * t
                    };
                    t = tq.clamp(0.1 * t, 0.5 * t);
                }
                _ => t *= 0.5,
            }
        }
        let Some((xn, s, fnew, gnew)) = accepted else {
            if b_scaled {
                // A stale Hessian approximation can give a poor direction: retry once along -g.
                b = identity();
                b_scaled = false;
                continue;
            }
            break;
        };

        let y: [f64; N] = std::array::from_fn(|i| gnew[i] - g[i]);
        let sy = dot(&s, &y);
        let yy = dot(&y, &y);
        // Skip the update without positive curvature so B stays positive definite.
        if sy > 1e-12 * dot(&s, &s).sqrt() * yy.sqrt() {
            if !b_scaled {
                b = identity().map(|r| r.map(|v| v * yy / sy));
                b_scaled = true;
            }
            let bs: [f64; N] = std::array::from_fn(|i| dot(&b[i], &s));
            let sbs = dot(&s, &bs);
            for i in 0..N {
                for j in 0..N {
                    b[i][j] += y[i] * y[j] / sy - bs[i] * bs[j] / sbs;
                }
            }
        }
        let change = (fx - fnew).abs() / fx.abs().max(fnew.abs()).max(1.0);
        x = xn;
        fx = fnew;
        g = gnew;
        if change <= stop.relative_tolerance {
            converged = true;
            break;
        }
    }
    Some(Outcome {
        x,
        f: fx,
        iterations,
        evaluations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_interior_and_bound_minima() {
        let stop = Stop {
            max_iterations: 200,
            gradient_tolerance: 1e-10,
            relative_tolerance: 0.0,
        };
        // An ill-conditioned, rotated quadratic with its minimum inside the box.
        let centre = [0.5, -1.0, 2.0];
        let quad = |x: &[f64; 3]| {
            let d: [f64; 3] = std::array::from_fn(|i| x[i] - centre[i]);
            let u = d[0] + d[1];
            let v = d[1] - d[2];
            let f = 100.0 * u * u + v * v + 0.1 * d[2] * d[2];
            let g = [200.0 * u, 200.0 * u + 2.0 * v, -2.0 * v + 0.2 * d[2]];
            Some((f, g))
        };
        let out = minimise(quad, [3.0, 3.0, -3.0], [-5.0; 3], [5.0; 3], &stop)
            .unwrap()
            .unwrap();
        assert!(out.converged);
        for (x, c) in out.x.iter().zip(&centre) {
            assert!((x - c).abs() < 1e-6, "{:?}", out.x);
        }
        // Same function with the first coordinate capped below its optimum: it must end on the cap.
        let out = minimise(quad, [-3.0, 3.0, -3.0], [-5.0; 3], [0.0, 5.0, 5.0], &stop)
            .unwrap()
            .unwrap();
        assert!(out.converged);
        assert_eq!(out.x[0], 0.0);
        let (_, g) = quad(&out.x).unwrap();
        assert!(
            g[0] < 0.0 && g[1].abs() < 1e-8 && g[2].abs() < 1e-8,
            "{g:?}"
        );
        // Unevaluable everywhere past x0 > 1: the line search must back off, not fail.
        let walled = |x: &[f64; 3]| if x[0] > 1.0 { None } else { quad(x) };
        let out = minimise(walled, [-3.0, 3.0, -3.0], [-5.0; 3], [5.0; 3], &stop)
            .unwrap()
            .unwrap();
        assert!(
            out.converged && (out.x[0] - centre[0]).abs() < 1e-6,
            "{:?}",
            out.x
        );
    }

    #[test]
    fn bad_boxes_are_errors() {
        let stop = Stop {
            max_iterations: 10,
            gradient_tolerance: 0.0,
            relative_tolerance: 0.0,
        };
        let f = |x: &[f64; 2]| Some((x[0] * x[0] + x[1] * x[1], [2.0 * x[0], 2.0 * x[1]]));
        assert!(matches!(
            minimise(f, [0.0; 2], [0.0, 1.0], [1.0, 1.0], &stop),
            Err(OptimError::InvalidBounds { index: 1, .. })
        ));
        assert!(matches!(
            minimise(f, [f64::NAN, 0.0], [-1.0; 2], [1.0; 2], &stop),
            Err(OptimError::NonFiniteX0 { index: 0, .. })
        ));
    }
}
