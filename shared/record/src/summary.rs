//! `summary.json`, typed: every key is a field of a serde struct, so writing and reading agree
//! at compile time. Non-finite numbers are written as `null` and read back as NaN.

use serde::{Deserialize, Deserializer, Serialize};
use terrain_mapping::Grid;
use terrain_mapping::metrics::MapMetrics;
use terrain_msgs::ExecutorReport;

fn nan_for_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The six map metrics, as `summary.json` spells them (serde's mirror of [`MapMetrics`]).
#[derive(Serialize, Deserialize)]
#[serde(remote = "MapMetrics")]
pub struct MetricsDef {
    #[serde(deserialize_with = "nan_for_null")]
    pub trace: f64,
    #[serde(deserialize_with = "nan_for_null")]
    pub trace_interesting: f64,
    #[serde(deserialize_with = "nan_for_null")]
    pub rmse: f64,
    #[serde(deserialize_with = "nan_for_null")]
    pub wrmse: f64,
    #[serde(deserialize_with = "nan_for_null")]
    pub mll: f64,
    #[serde(deserialize_with = "nan_for_null")]
    pub wmll: f64,
}

/// The map grid.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct GridSummary {
    pub rows: usize,
    pub cols: usize,
    pub resolution_m: f64,
    pub origin_x_m: f64,
    pub origin_y_m: f64,
}

impl From<&Grid> for GridSummary {
    fn from(g: &Grid) -> Self {
        Self {
            rows: g.rows,
            cols: g.cols,
            resolution_m: g.resolution_m,
            origin_x_m: g.origin_x_m,
            origin_y_m: g.origin_y_m,
        }
    }
}

/// One replan's timings and objective.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReplanSummary {
    pub plan: usize,
    pub t_start_s: f64,
    pub evaluations: usize,
    pub lattice_evaluations: usize,
    pub precompute_s: f64,
    pub lattice_s: f64,
    pub optimise_s: f64,
    pub objective: Option<f64>,
    pub lattice_objective: Option<f64>,
    pub fallback: Option<String>,
}

/// A mission's timings.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MissionTimings {
    pub prior_build_s: f64,
    pub fusion_update_s: Vec<f64>,
    pub fusion_total_s: f64,
    pub replans: Vec<ReplanSummary>,
    pub evaluations_total: usize,
}

/// `summary.json` of a mission (`sim` or `mission`); `extra` adds its keys at the top level
/// (`mission_wall_s` for `sim`, the pipeline's counters for `mission`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MissionSummary<E> {
    pub command: String,
    pub planner: String,
    pub seed: u64,
    pub ground_truth: String,
    pub cluster_radius_cells: Option<usize>,
    pub grid: GridSummary,
    pub budget_s: f64,
    pub mission_time_s: f64,
    pub frames: usize,
    pub measurements: usize,
    pub plans: usize,
    #[serde(with = "MetricsDef")]
    pub prior: MapMetrics,
    #[serde(rename = "final", with = "MetricsDef")]
    pub final_metrics: MapMetrics,
    #[serde(with = "MetricsDef")]
    pub time_averaged: MapMetrics,
    pub timings: MissionTimings,
    /// Which executor flew and how; absent in run directories from before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub executor: Option<ExecutorSummary>,
    #[serde(flatten)]
    pub extra: E,
}

/// The executor's counters, each by its [`ExecutorReport`] field name (zero for the simulated
/// executor).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkSummary {
    pub tracking_samples: u64,
    pub setpoints_sent: u64,
    pub heartbeats: u64,
    pub frames_received: u64,
    pub garbage_bytes: u64,
    pub crc_errors: u64,
    pub unknown_messages: u64,
    pub malformed: u64,
    pub non_finite: u64,
    pub foreign: u64,
    pub link_losses: u64,
    pub pilot_takeovers: u64,
    pub camera_triggers: u64,
}

impl From<&ExecutorReport> for LinkSummary {
    fn from(r: &ExecutorReport) -> Self {
        Self {
            tracking_samples: r.tracking_samples,
            setpoints_sent: r.setpoints_sent,
            heartbeats: r.heartbeats,
            frames_received: r.frames_received,
            garbage_bytes: r.garbage_bytes,
            crc_errors: r.crc_errors,
            unknown_messages: r.unknown_messages,
            malformed: r.malformed,
            non_finite: r.non_finite,
            foreign: r.foreign,
            link_losses: r.link_losses,
            pilot_takeovers: r.pilot_takeovers,
            camera_triggers: r.camera_triggers,
        }
    }
}

/// The tracking error (setpoint to reported position) over all samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackingSummary {
    pub samples: usize,
    #[serde(deserialize_with = "nan_for_null")]
    pub error_p50_m: f64,
    #[serde(deserialize_with = "nan_for_null")]
    pub error_p95_m: f64,
    #[serde(deserialize_with = "nan_for_null")]
    pub error_max_m: f64,
}

/// One pause of the mission.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PauseSummary {
    pub t_s: f64,
    /// `pilot` or `link-lost`.
    pub cause: String,
    /// How long it lasted; `null` when the mission ended paused.
    pub paused_s: Option<f64>,
}

/// `executor`: which executor flew, how the mission ended and what the link saw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExecutorSummary {
    /// `sim` or `mavlink`.
    pub kind: String,
    /// `budget`, `pilot`, `link-lost` or `interrupted`.
    pub ended: String,
    /// Mission time at the end.
    pub t_end_s: f64,
    /// Wall clock (UNIX ns) at mission time 0; 0 in simulated time.
    pub origin_unix_ns: u64,
    pub link: LinkSummary,
    /// Absent without tracking samples.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracking: Option<TrackingSummary>,
    /// Plans flown slower than planned to stay within the speed and acceleration limits.
    pub plans_slowed: usize,
    /// Plans not flown because they leave the flight bounds.
    pub plans_refused: usize,
    pub pauses: Vec<PauseSummary>,
}

/// The top-level key `sim` adds.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct SimExtra {
    /// Wall time of the simulated flight (planning, fusion, metrics), not of the writing.
    #[serde(deserialize_with = "nan_for_null")]
    pub mission_wall_s: f64,
}

/// A survey's timings.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SurveyTimings {
    pub prior_build_s: f64,
    pub fusion_update_s: Vec<f64>,
    pub fusion_total_s: f64,
    pub fusion_mean_s: f64,
    pub fusion_max_s: f64,
}

/// `summary.json` of a survey.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SurveySummary {
    pub command: String,
    /// The image folder of `survey --images` (absolute), which `replay --from-images` reads.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub images: Option<String>,
    /// The poses file of that folder's survey (absolute).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub images_poses: Option<String>,
    /// The run directory a `replay` re-fused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_of: Option<String>,
    pub seed: u64,
    pub ground_truth: String,
    pub cluster_radius_cells: Option<usize>,
    pub grid: GridSummary,
    pub frames: usize,
    pub measurements: usize,
    #[serde(with = "MetricsDef")]
    pub prior: MapMetrics,
    #[serde(rename = "final", with = "MetricsDef")]
    pub final_metrics: MapMetrics,
    pub timings: SurveyTimings,
}

/// The text of a summary: pretty JSON with sorted keys and a final newline.
pub fn to_json_text<T: Serialize>(summary: &T) -> Result<String, serde_json::Error> {
    // Through a Value so that the keys come out sorted, whatever the field order.
    let value = serde_json::to_value(summary)?;
    Ok(format!("{value:#}\n"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One metrics object, through [`MetricsDef`].
    #[derive(Debug, Serialize, Deserialize)]
    struct Metrics(#[serde(with = "MetricsDef")] MapMetrics);

    #[test]
    fn non_finite_metrics_are_null_and_read_back_as_nan() {
        let m = MapMetrics {
            trace: 1.5,
            trace_interesting: f64::NAN,
            rmse: 0.1,
            wrmse: f64::INFINITY,
            mll: -1.0,
            wmll: -2.0,
        };
        let text = to_json_text(&Metrics(m)).unwrap();
        assert!(text.contains("\"trace_interesting\": null"), "{text}");
        let Metrics(back) = serde_json::from_str(&text).unwrap();
        assert!(back.trace_interesting.is_nan() && back.wrmse.is_nan());
        assert_eq!(back.trace, 1.5);
    }

    #[test]
    fn a_missing_key_is_an_error_not_a_nan() {
        let e = serde_json::from_str::<Metrics>(
            r#"{"trace": 1, "trace_interesting": 1, "rmse": 1, "wrmse": 1, "mll": 1}"#,
        )
        .unwrap_err();
        assert!(e.to_string().contains("wmll"), "{e}");
    }

    #[test]
    fn every_link_counter_is_written_by_its_field_name() {
        let r = ExecutorReport {
            tracking_samples: 1,
            setpoints_sent: 2,
            heartbeats: 3,
            frames_received: 4,
            garbage_bytes: 5,
            crc_errors: 6,
            unknown_messages: 7,
            malformed: 8,
            non_finite: 9,
            foreign: 10,
            link_losses: 11,
            pilot_takeovers: 12,
            camera_triggers: 13,
            ..ExecutorReport::default()
        };
        let value = serde_json::to_value(LinkSummary::from(&r)).unwrap();
        let names = [
            "tracking_samples",
            "setpoints_sent",
            "heartbeats",
            "frames_received",
            "garbage_bytes",
            "crc_errors",
            "unknown_messages",
            "malformed",
            "non_finite",
            "foreign",
            "link_losses",
            "pilot_takeovers",
            "camera_triggers",
        ];
        assert_eq!(value.as_object().unwrap().len(), names.len());
        for (k, name) in names.iter().enumerate() {
            assert_eq!(value[name], k as u64 + 1, "{name}");
        }
    }

    #[test]
    fn sim_extra_is_a_top_level_key() {
        let text = to_json_text(&SimExtra {
            mission_wall_s: 2.5,
        })
        .unwrap();
        assert_eq!(text, "{\n  \"mission_wall_s\": 2.5\n}\n");
    }
}
