//! Map quality against a known ground truth; docs/REPRODUCTION.md gives the definitions and how
//! the runs aggregate them.
//!
//! - RMSE over all cells.
//! - WRMSE = sqrt(sum w_i e_i^2), w = min-max normalised ground truth scaled to sum to 1.
//! - MLL = mean over cells of 0.5 log(2 pi P_ii) + e_i^2 / (2 P_ii); WMLL the w-weighted sum.
//! - trace = Tr(P); trace_interesting sums P_ii over cells whose mean is >= mu_th.

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapMetrics {
    pub trace: f64,
    pub trace_interesting: f64,
    pub rmse: f64,
    pub wrmse: f64,
    pub mll: f64,
    pub wmll: f64,
}

/// Sum of the variances of cells whose mean is >= `threshold` (the planner's thresholded trace).
pub fn trace_interesting(mean: &[f64], variances: &[f64], threshold: f64) -> f64 {
    mean.iter()
        .zip(variances)
        .filter(|(m, _)| **m >= threshold)
        .map(|(_, v)| v)
        .sum()
}

/// The weights of WRMSE and WMLL: ground truth min-max normalised, then scaled to sum to 1.
/// A constant ground truth weighs every cell equally.
pub fn weights(ground_truth: &[f64]) -> Vec<f64> {
    let lo = ground_truth.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = ground_truth
        .iter()
        .cloned()
        .fold(f64::NEG_INFINITY, f64::max);
    let n = ground_truth.len() as f64;
    if hi <= lo || !hi.is_finite() || !lo.is_finite() {
        return vec![1.0 / n; ground_truth.len()];
    }
    let w: Vec<f64> = ground_truth.iter().map(|g| (g - lo) / (hi - lo)).collect();
    let total: f64 = w.iter().sum();
    w.into_iter().map(|x| x / total).collect()
}

/// All metrics at once. `variances` is the covariance diagonal.
pub fn compute(
    mean: &[f64],
    variances: &[f64],
    ground_truth: &[f64],
    threshold: f64,
) -> MapMetrics {
    assert_eq!(mean.len(), variances.len());
    assert_eq!(mean.len(), ground_truth.len());
    let n = mean.len() as f64;
    let w = weights(ground_truth);
    let (mut se, mut wse, mut ll, mut wll) = (0.0, 0.0, 0.0, 0.0);
    for i in 0..mean.len() {
        let e = ground_truth[i] - mean[i];
        let p = variances[i];
        let loss = 0.5 * (2.0 * std::f64::consts::PI * p).ln() + e * e / (2.0 * p);
        se += e * e;
        wse += w[i] * e * e;
        ll += loss;
        wll += w[i] * loss;
    }
    MapMetrics {
        trace: variances.iter().sum(),
        trace_interesting: trace_interesting(mean, variances, threshold),
        rmse: (se / n).sqrt(),
        wrmse: wse.sqrt(),
        mll: ll / n,
        wmll: wll,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn hand_computed_case() {
        let gt = [0.0, 0.5, 1.0, 1.0];
        let mu = [0.1, 0.5, 0.7, 1.0];
        let var = [0.1, 0.2, 0.3, 0.4];
        let m = compute(&mu, &var, &gt, 0.5);
        // Errors 0.1, 0, 0.3, 0.
        assert!((m.rmse - (0.1f64.powi(2) + 0.3f64.powi(2)).sqrt() / 2.0).abs() < 1e-15);
        // Weights (0, .5, 1, 1) / 2.5.
        let wrmse = (1.0 / 2.5 * 0.09f64).sqrt();
        assert!((m.wrmse - wrmse).abs() < 1e-15);
        let loss = |p: f64, e: f64| 0.5 * (2.0 * PI * p).ln() + e * e / (2.0 * p);
        let l = [
            loss(0.1, 0.1),
            loss(0.2, 0.0),
            loss(0.3, 0.3),
            loss(0.4, 0.0),
        ];
        assert!((m.mll - l.iter().sum::<f64>() / 4.0).abs() < 1e-14);
        let wmll = (0.5 * l[1] + l[2] + l[3]) / 2.5;
        assert!((m.wmll - wmll).abs() < 1e-14);
        assert!((m.trace - 1.0).abs() < 1e-15);
        // Cells with mean >= 0.5: the last three.
        assert!((m.trace_interesting - 0.9).abs() < 1e-15);
    }

    #[test]
    fn perfect_map_has_zero_error() {
        let gt = [0.2, 0.4, 0.9];
        let m = compute(&gt, &[1.0; 3], &gt, 0.0);
        assert_eq!(m.rmse, 0.0);
        assert_eq!(m.wrmse, 0.0);
        assert!((m.mll - 0.5 * (2.0 * PI).ln()).abs() < 1e-15);
    }

    #[test]
    fn constant_truth_weighs_cells_equally() {
        let w = weights(&[0.3; 4]);
        assert_eq!(w, vec![0.25; 4]);
    }
}
