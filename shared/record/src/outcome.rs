//! What a mission produced, and the one builder that both the in-process mission and the
//! recorder process fill.

use crate::executor::ExecutorRecord;
use crate::rundir::RunLog;
use terrain_mapping::metrics::MapMetrics;
use terrain_mapping::{FieldMap, Measurement};
use terrain_mission::{PathSampler, PlanStep, PlannerChoice};
use terrain_sim::ground_truth::GroundTruth;

/// One executed (or refused) plan.
#[derive(Debug, Clone)]
pub struct PlanRecord {
    pub index: usize,
    /// Mission time at which the plan starts (or was refused).
    pub t_start_s: f64,
    /// The plan and how it was found; its trajectory is the one flown (slowed down by
    /// `time_scale`).
    pub step: PlanStep,
    /// Mission times of the captures taken along it.
    pub measurement_times_s: Vec<f64>,
    /// How long it was flown (shorter than its duration when the budget cut it).
    pub flown_s: f64,
    /// The factor its segment times were multiplied by to stay within the vehicle's limits;
    /// 1 when flown as planned.
    pub time_scale: f64,
    /// It leaves the flight bounds and was not flown.
    pub refused: bool,
}

/// The map after one fused frame, for figures of the map's evolution.
#[derive(Debug, Clone)]
pub struct FrameSnapshot {
    pub t_s: f64,
    pub mean: Vec<f64>,
    pub variances: Vec<f64>,
}

/// One fused frame as a mission records it: when and where it was taken, the metrics after it,
/// how long the fusion took, and the map after it when [`MissionRecord::wants_map`] asked for it.
#[derive(Debug, Clone)]
pub struct FrameEntry {
    pub t_s: f64,
    pub pose: [f64; 3],
    pub metrics: MapMetrics,
    pub fusion_s: f64,
    pub map: Option<FrameSnapshot>,
}

/// A frame's map kept for the evolution figure, with the capture's place in the log.
#[derive(Debug, Clone)]
pub struct KeptSnapshot {
    /// Index of the capture in [`RunLog::captures`].
    pub capture: usize,
    /// First or middle.
    pub which: &'static str,
    pub map: FrameSnapshot,
}

/// Which frames' maps the evolution figure shows, decided frame by frame so a mission of any
/// length keeps two maps, not one per frame: the first capture, and the middle one (the first
/// at or after half the budget).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvolutionPicks {
    pub half_t_s: f64,
}

impl EvolutionPicks {
    pub fn new(budget_s: f64) -> Self {
        Self {
            half_t_s: budget_s / 2.0,
        }
    }

    /// Whether a frame at `t_s` is the middle capture's candidate.
    pub fn is_middle(&self, t_s: f64) -> bool {
        t_s >= self.half_t_s
    }
}

/// Everything a mission produced.
pub struct MissionOutcome {
    pub planner: PlannerChoice,
    pub seed: u64,
    pub truth: GroundTruth,
    pub map: FieldMap,
    pub prior_metrics: MapMetrics,
    pub log: RunLog,
    /// The flown path at 10 Hz: (t, position).
    pub trajectory: Vec<(f64, [f64; 3])>,
    pub plans: Vec<PlanRecord>,
    /// The maps of the evolution figure (first and middle capture), in time order.
    pub frames: Vec<KeptSnapshot>,
    pub prior_build_s: f64,
    pub fusion_s: Vec<f64>,
    pub mission_time_s: f64,
    /// What the executor reported; `None` writes no `executor` section.
    pub executor: Option<ExecutorRecord>,
}

/// Collects a mission frame by frame and plan by plan into a [`MissionOutcome`].
pub struct MissionRecord {
    planner: PlannerChoice,
    seed: u64,
    truth: GroundTruth,
    prior_metrics: MapMetrics,
    prior_build_s: f64,
    log: RunLog,
    path: PathSampler,
    plans: Vec<PlanRecord>,
    picks: EvolutionPicks,
    frames: Vec<KeptSnapshot>,
    fusion_s: Vec<f64>,
    executor: Option<ExecutorRecord>,
}

impl MissionRecord {
    pub fn new(
        planner: PlannerChoice,
        seed: u64,
        truth: GroundTruth,
        prior_metrics: MapMetrics,
        prior_build_s: f64,
        picks: EvolutionPicks,
        log: RunLog,
    ) -> Self {
        Self {
            planner,
            seed,
            truth,
            prior_metrics,
            prior_build_s,
            log,
            path: PathSampler::new(),
            plans: Vec::new(),
            picks,
            frames: Vec::new(),
            fusion_s: Vec::new(),
            executor: None,
        }
    }

    /// Which map the next frame, at `t_s`, should come with (None: no map is kept for it).
    pub fn wants_map(&self, t_s: f64) -> Option<&'static str> {
        if self.log.captures.is_empty() {
            Some("first")
        } else if self.picks.is_middle(t_s) && !self.frames.iter().any(|k| k.which == "middle") {
            Some("middle")
        } else {
            None
        }
    }

    /// Records one fused frame and its measurements.
    pub fn frame(&mut self, frame: u64, batch: &[Measurement], e: FrameEntry) {
        self.keep_map(e.t_s, e.map);
        let p = e.pose;
        self.log
            .frame(frame, e.t_s, (p[0], p[1], p[2]), batch, e.metrics);
        self.fusion_s.push(e.fusion_s);
    }

    /// As [`MissionRecord::frame`] for a frame whose `rows` measurement rows were streamed
    /// into the run's `measurements.csv`.
    pub fn frame_streamed(&mut self, rows: usize, e: FrameEntry) {
        self.keep_map(e.t_s, e.map);
        let p = e.pose;
        self.log
            .frame_streamed(e.t_s, (p[0], p[1], p[2]), rows, e.metrics);
        self.fusion_s.push(e.fusion_s);
    }

    fn keep_map(&mut self, t_s: f64, map: Option<FrameSnapshot>) {
        if let (Some(which), Some(map)) = (self.wants_map(t_s), map) {
            self.frames.push(KeptSnapshot {
                capture: self.log.captures.len(),
                which,
                map,
            });
        }
    }

    /// Records a flown plan; the flown path is sampled along it up to mission time `end_s`. A
    /// refused plan adds nothing to the path.
    pub fn plan(&mut self, record: PlanRecord, end_s: f64) {
        if !record.refused {
            self.path
                .extend(&record.step.trajectory, record.t_start_s, end_s);
        }
        self.plans.push(record);
    }

    /// Records what the executor reported: its kind, the ending, counters, tracking, pauses.
    pub fn executor(&mut self, record: ExecutorRecord) {
        self.executor = Some(record);
    }

    pub fn plans(&self) -> &[PlanRecord] {
        &self.plans
    }

    /// The mission's outcome, with the final map.
    pub fn finish(self, map: FieldMap, mission_time_s: f64) -> MissionOutcome {
        MissionOutcome {
            planner: self.planner,
            seed: self.seed,
            truth: self.truth,
            map,
            prior_metrics: self.prior_metrics,
            log: self.log,
            trajectory: self.path.path,
            plans: self.plans,
            frames: self.frames,
            prior_build_s: self.prior_build_s,
            fusion_s: self.fusion_s,
            mission_time_s,
            executor: self.executor,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics() -> MapMetrics {
        MapMetrics {
            trace: 1.0,
            trace_interesting: 0.5,
            rmse: 0.1,
            wrmse: 0.1,
            mll: 0.0,
            wmll: 0.0,
        }
    }

    /// However long the mission, two maps are kept: the first capture's and the first at or
    /// after half the budget.
    #[test]
    fn a_long_mission_keeps_the_first_and_the_middle_map_only() {
        let truth = GroundTruth {
            rows: 1,
            cols: 2,
            values: vec![0.0, 1.0],
            cluster_radius_cells: None,
            description: "test".into(),
        };
        let mut r = MissionRecord::new(
            PlannerChoice::Cmaes,
            1,
            truth,
            metrics(),
            0.0,
            EvolutionPicks::new(100.0),
            RunLog::streamed(),
        );
        for k in 0..1000u64 {
            let t_s = k as f64 * 0.1;
            let map = r.wants_map(t_s).map(|_| FrameSnapshot {
                t_s,
                mean: vec![t_s; 2],
                variances: vec![1.0; 2],
            });
            r.frame_streamed(
                3,
                FrameEntry {
                    t_s,
                    pose: [0.0, 0.0, 5.0],
                    metrics: metrics(),
                    fusion_s: 0.01,
                    map,
                },
            );
        }
        let kept: Vec<(usize, &str, f64)> = r
            .frames
            .iter()
            .map(|k| (k.capture, k.which, k.map.t_s))
            .collect();
        assert_eq!(kept, vec![(0, "first", 0.0), (500, "middle", 50.0)]);
        assert_eq!(r.log.measurement_rows, 3000);
        assert_eq!(r.log.captures.len(), 1000);
    }
}
