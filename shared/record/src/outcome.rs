//! What a mission produced, and the one builder that both the in-process mission and the
//! recorder process fill.

use crate::executor::ExecutorRecord;
use crate::rundir::RunLog;
use terrain_mapping::metrics::MapMetrics;
use terrain_mapping::{GaussianMap, Measurement};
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

/// Everything a mission produced.
pub struct MissionOutcome {
    pub planner: PlannerChoice,
    pub seed: u64,
    pub truth: GroundTruth,
    pub map: GaussianMap,
    pub prior_metrics: MapMetrics,
    pub log: RunLog,
    /// The flown path at 10 Hz: (t, position).
    pub trajectory: Vec<(f64, [f64; 3])>,
    pub plans: Vec<PlanRecord>,
    pub frames: Vec<FrameSnapshot>,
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
    frames: Vec<FrameSnapshot>,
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
    ) -> Self {
        Self {
            planner,
            seed,
            truth,
            prior_metrics,
            prior_build_s,
            log: RunLog::new(),
            path: PathSampler::new(),
            plans: Vec::new(),
            frames: Vec::new(),
            fusion_s: Vec::new(),
            executor: None,
        }
    }

    /// Records one fused frame: its measurements and metrics, the map after it and how long the
    /// fusion took.
    pub fn frame(
        &mut self,
        frame: u64,
        pose: [f64; 3],
        batch: &[Measurement],
        metrics: MapMetrics,
        snapshot: FrameSnapshot,
        fusion_s: f64,
    ) {
        let t_s = snapshot.t_s;
        self.log
            .frame(frame, t_s, (pose[0], pose[1], pose[2]), batch, metrics);
        self.fusion_s.push(fusion_s);
        self.frames.push(snapshot);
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
    pub fn finish(self, map: GaussianMap, mission_time_s: f64) -> MissionOutcome {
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
