//! The executor's side of a mission record: which executor flew, how the mission ended, the
//! link counters, the pauses and the tracking (setpoint against reported position), and how
//! they go into `tracking.csv` and the `executor` object of `summary.json`.

use crate::summary::{ExecutorSummary, LinkSummary, PauseSummary, TrackingSummary};
use serde::{Deserialize, Serialize};
use terrain_msgs::{ExecutorReport, TrackingSample, ending, executor_kind};

/// The executor's [`ExecutorReport`] as recorded (serde, so the recorder can journal it).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FlightReport {
    /// [`executor_kind`].
    pub kind: u32,
    /// [`ending`].
    pub ended: u32,
    /// Mission time at the end (s).
    pub t_s: f64,
    /// Wall clock (UNIX ns) at mission time 0; 0 in simulated time.
    pub origin_unix_ns: u64,
    pub link: LinkSummary,
}

impl From<&ExecutorReport> for FlightReport {
    fn from(r: &ExecutorReport) -> Self {
        Self {
            kind: r.kind,
            ended: r.ended,
            t_s: r.t_s,
            origin_unix_ns: r.origin_unix_ns,
            link: LinkSummary::from(r),
        }
    }
}

/// A pause of the mission.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pause {
    /// Mission time at which it paused.
    pub t_s: f64,
    /// Why: an [`ending`] code (the pilot took the vehicle, or the link was lost).
    pub cause: u32,
    /// How long it lasted; `None` when the mission ended paused.
    pub paused_s: Option<f64>,
}

/// What the executor reported about the flight.
#[derive(Debug, Clone, PartialEq)]
pub struct ExecutorRecord {
    /// Kind, ending, end time, clock origin and link counters.
    pub report: FlightReport,
    /// Setpoint and reported position, in sample order.
    pub tracking: Vec<TrackingSample>,
    pub pauses: Vec<Pause>,
}

impl ExecutorRecord {
    /// The in-process simulated flight: ended by the budget at `t_end_s`, nothing tracked.
    pub fn simulated(t_end_s: f64) -> Self {
        Self {
            report: FlightReport {
                kind: executor_kind::SIM,
                ended: ending::BUDGET,
                t_s: t_end_s,
                ..FlightReport::default()
            },
            tracking: Vec::new(),
            pauses: Vec::new(),
        }
    }
}

/// The name of an [`executor_kind`] in `summary.json`.
pub fn kind_name(kind: u32) -> &'static str {
    match kind {
        executor_kind::SIM => "sim",
        executor_kind::MAVLINK => "mavlink",
        executor_kind::IMAGES => "images",
        _ => "unknown",
    }
}

/// The name of an [`ending`] code in `summary.json`.
pub fn ending_name(code: u32) -> &'static str {
    ending::name(code).unwrap_or("unknown")
}

/// Distance between the setpoint and the reported position (m).
pub fn tracking_error(s: &TrackingSample) -> f64 {
    let d = [0, 1, 2].map(|k| s.planned[k] - s.reported[k]);
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// `tracking.csv`: one row per sample.
pub const TRACKING_HEADER: [&str; 9] = [
    "t_s",
    "plan",
    "planned_x_m",
    "planned_y_m",
    "planned_altitude_m",
    "reported_x_m",
    "reported_y_m",
    "reported_altitude_m",
    "error_m",
];

/// The rows of `tracking.csv`, `{}` formatting.
pub fn tracking_rows(samples: &[TrackingSample]) -> impl Iterator<Item = Vec<String>> + '_ {
    samples.iter().map(|s| {
        let mut row = vec![s.t_s.to_string(), s.plan.to_string()];
        row.extend(s.planned.iter().chain(&s.reported).map(|v| v.to_string()));
        row.push(tracking_error(s).to_string());
        row
    })
}

/// The `q` quantile (0-1) of sorted values, interpolated linearly between the two nearest
/// ranks (numpy's default); NaN when empty.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    let Some(last) = sorted.len().checked_sub(1) else {
        return f64::NAN;
    };
    let pos = q.clamp(0.0, 1.0) * last as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(last);
    sorted[lo] + (pos - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The error's statistics over the samples whose error is finite; `None` without samples.
pub fn tracking_summary(samples: &[TrackingSample]) -> Option<TrackingSummary> {
    if samples.is_empty() {
        return None;
    }
    let mut errors: Vec<f64> = samples
        .iter()
        .map(tracking_error)
        .filter(|e| e.is_finite())
        .collect();
    errors.sort_by(f64::total_cmp);
    Some(TrackingSummary {
        samples: samples.len(),
        error_p50_m: quantile(&errors, 0.5),
        error_p95_m: quantile(&errors, 0.95),
        error_max_m: errors.last().copied().unwrap_or(f64::NAN),
    })
}

/// The `executor` object of `summary.json`; the plan counts come from the plan records.
pub fn executor_summary(
    e: &ExecutorRecord,
    plans_slowed: usize,
    plans_refused: usize,
) -> ExecutorSummary {
    let r = &e.report;
    ExecutorSummary {
        kind: kind_name(r.kind).to_string(),
        ended: ending_name(r.ended).to_string(),
        t_end_s: r.t_s,
        origin_unix_ns: r.origin_unix_ns,
        link: r.link,
        tracking: tracking_summary(&e.tracking),
        plans_slowed,
        plans_refused,
        pauses: e
            .pauses
            .iter()
            .map(|p| PauseSummary {
                t_s: p.t_s,
                cause: ending_name(p.cause).to_string(),
                paused_s: p.paused_s,
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(sample: u64, t_s: f64, planned: [f64; 3], reported: [f64; 3]) -> TrackingSample {
        TrackingSample {
            sample,
            plan: sample / 2,
            t_s,
            planned,
            reported,
            ..TrackingSample::default()
        }
    }

    #[test]
    fn quantiles_interpolate_between_ranks() {
        let v = [1.0, 2.0, 3.0, 4.0, 10.0];
        assert_eq!(quantile(&v, 0.5), 3.0);
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 10.0);
        // Rank 0.95 * 4 = 3.8: 4 + 0.8 * (10 - 4).
        assert!((quantile(&v, 0.95) - 8.8).abs() < 1e-12);
        assert_eq!(quantile(&[7.0], 0.95), 7.0);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn tracking_statistics_over_the_errors() {
        // Errors 0, 1, 2, ..., 10 m along x.
        let samples: Vec<TrackingSample> = (0..=10)
            .map(|k| sample(k, k as f64 * 0.05, [0.0, 0.0, 5.0], [k as f64, 0.0, 5.0]))
            .collect();
        let s = tracking_summary(&samples).unwrap();
        assert_eq!(s.samples, 11);
        assert_eq!(s.error_p50_m, 5.0);
        assert!((s.error_p95_m - 9.5).abs() < 1e-12);
        assert_eq!(s.error_max_m, 10.0);
        assert!(tracking_summary(&[]).is_none());
    }

    #[test]
    fn the_error_is_the_distance_in_three_dimensions() {
        let s = sample(0, 0.0, [1.0, 2.0, 3.0], [4.0, 6.0, 3.0]);
        assert_eq!(tracking_error(&s), 5.0);
        let rows: Vec<Vec<String>> = tracking_rows(&[s]).collect();
        assert_eq!(rows[0], ["0", "0", "1", "2", "3", "4", "6", "3", "5"]);
        assert_eq!(rows[0].len(), TRACKING_HEADER.len());
    }

    #[test]
    fn the_summary_names_the_kind_the_ending_and_each_pause_cause() {
        let mut e = ExecutorRecord::simulated(40.0);
        let s = executor_summary(&e, 0, 0);
        assert_eq!((s.kind.as_str(), s.ended.as_str()), ("sim", "budget"));
        assert_eq!(s.t_end_s, 40.0);
        assert!(s.tracking.is_none() && s.pauses.is_empty());
        e.report.kind = executor_kind::MAVLINK;
        e.report.ended = ending::LINK_LOST;
        e.pauses = vec![
            Pause {
                t_s: 3.0,
                cause: ending::PILOT,
                paused_s: Some(1.5),
            },
            Pause {
                t_s: 9.0,
                cause: ending::LINK_LOST,
                paused_s: None,
            },
        ];
        let s = executor_summary(&e, 2, 1);
        assert_eq!(
            (s.kind.as_str(), s.ended.as_str()),
            ("mavlink", "link-lost")
        );
        assert_eq!((s.plans_slowed, s.plans_refused), (2, 1));
        assert_eq!(s.pauses[0].cause, "pilot");
        assert_eq!(s.pauses[1].cause, "link-lost");
        assert_eq!(s.pauses[1].paused_s, None);
        assert_eq!(kind_name(7), "unknown");
        assert_eq!(ending_name(9), "unknown");
    }
}
