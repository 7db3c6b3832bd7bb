//! Time averages of metric curves, as the paper's Table I takes them.

use terrain_mapping::metrics::MapMetrics;

/// Zero-order-hold time average of a metric curve on 0, dt, ..., t_end, as the paper's table
/// does (MATLAB `resample(..., 'zoh')` then `mean(..., 'omitnan')`): ticks before the first sample
/// have no value and are left out.
pub fn time_average(samples: &[(f64, f64)], t_end: f64, dt: f64) -> f64 {
    let ticks = (t_end / dt + 1e-9).floor() as usize;
    let (mut sum, mut count, mut k) = (0.0, 0usize, 0usize);
    for i in 0..=ticks {
        let t = i as f64 * dt;
        while k < samples.len() && samples[k].0 <= t + 1e-9 {
            k += 1;
        }
        if k > 0 {
            sum += samples[k - 1].1;
            count += 1;
        }
    }
    if count == 0 {
        f64::NAN
    } else {
        sum / count as f64
    }
}

/// Time averages of every metric of a curve (time, metrics after that frame) on 0:0.1:budget,
/// zero-order hold as [`time_average`].
pub fn time_averaged_curve(curve: &[(f64, MapMetrics)], budget_s: f64) -> MapMetrics {
    let pick = |f: fn(&MapMetrics) -> f64| -> f64 {
        let s: Vec<(f64, f64)> = curve.iter().map(|(t, m)| (*t, f(m))).collect();
        time_average(&s, budget_s, 0.1)
    };
    MapMetrics {
        trace: pick(|m| m.trace),
        trace_interesting: pick(|m| m.trace_interesting),
        rmse: pick(|m| m.rmse),
        wrmse: pick(|m| m.wrmse),
        mll: pick(|m| m.mll),
        wmll: pick(|m| m.wmll),
    }
}
