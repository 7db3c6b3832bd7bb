//! **executor**: owns mission time. Asks for plans, flies them, fires the camera at every
//! measurement site, stops at the flight-time budget and announces the end of the mission.
//!
//! Subscribes `plan`, `snapshot` (to know fusion is up); publishes `plan_request`, `capture`,
//! `status`.

use crate::common::{Clock, CommonArgs, Outcome, exit_code, init_tracing, wait_until};
use clap::Parser;
use std::ffi::OsString;
use std::process::ExitCode;
use std::time::{Duration, Instant};
use terrain_config::Config;
use terrain_msgs::bus::{Bus, Pub, Sub, stream_publisher, subscriber, subscribers};
use terrain_msgs::{
    CONTRACT_VERSION, CaptureEvent, PlanHeader, PlanRequest, StatusEvent, decode_plan, status,
};
use terrain_planning::trajectory::Trajectory;

#[derive(Debug, Parser)]
#[command(
    name = "terrain-executor",
    about = "Pipeline process: flies plans, fires the camera, owns mission time and the budget",
    long_about = "Subscribes `terrain-ipp/v1/plan` and `terrain-ipp/v1/snapshot`; publishes \
                  `terrain-ipp/v1/plan_request`, `terrain-ipp/v1/capture` and \
                  `terrain-ipp/v1/status`. Waits until every process is connected, then flies: \
                  in lockstep it asks for the next plan once the current one is flown (the \
                  planner waits for every frame to be fused); in realtime it asks for the next \
                  plan as soon as it starts flying one, and hovers when a plan is late. Sends \
                  DONE when the budget is spent."
)]
pub struct ExecutorArgs {
    #[command(flatten)]
    pub common: CommonArgs,
}

pub fn main_from(args: impl IntoIterator<Item = OsString>) -> ExitCode {
    let args = ExecutorArgs::parse_from(args);
    init_tracing("executor", &args.common.log_level);
    exit_code(
        "executor",
        args.common.load_config().and_then(|c| run(&args, &c)),
    )
}

struct Ports {
    requests: Pub<PlanRequest>,
    captures: Pub<CaptureEvent>,
    status: Pub<StatusEvent>,
    plans: Sub<[f64], PlanHeader>,
}

impl Ports {
    fn status(
        &self,
        kind: u32,
        plan: u64,
        frames: u64,
        t_s: f64,
        value: f64,
    ) -> anyhow::Result<()> {
        self.status.send_copy(StatusEvent {
            contract: CONTRACT_VERSION,
            kind,
            plan,
            frames,
            t_s,
            value,
        })?;
        Ok(())
    }

    fn request(
        &self,
        plan: u64,
        t_s: f64,
        start: [f64; 3],
        frames: u64,
        budget: f64,
    ) -> anyhow::Result<()> {
        self.requests.send_copy(PlanRequest {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            plan,
            t_s,
            start,
            frames_required: frames,
            remaining_budget_s: budget - t_s,
        })?;
        Ok(())
    }

    fn capture(&self, frame: u64, plan: u64, t_s: f64, pose: [f64; 3]) -> anyhow::Result<()> {
        self.captures.send_copy(CaptureEvent {
            contract: CONTRACT_VERSION,
            _reserved: 0,
            frame,
            plan,
            t_s,
            pose,
        })?;
        Ok(())
    }

    /// Plan `index` if it has arrived (others are logged and dropped).
    fn take_plan(&self, index: u64, coeffs: usize) -> anyhow::Result<Option<(Trajectory, bool)>> {
        while let Some(s) = self.plans.receive()? {
            let h = *s.user_header();
            if h.plan != index {
                tracing::warn!(
                    "executor: ignoring plan {} while waiting for {index}",
                    h.plan
                );
                continue;
            }
            let parts = match decode_plan(&h, s.payload()) {
                Ok(p) => p,
                Err(e) => anyhow::bail!("plan {index} is unusable: {e}"),
            };
            if h.coeffs as usize != coeffs {
                tracing::warn!(
                    "executor: plan {index} has {} coefficients per segment (config: {coeffs})",
                    h.coeffs
                );
            }
            let traj = Trajectory::from_parts(
                h.coeffs as usize,
                h.derivative as usize,
                parts.durations_s,
                parts.coefficients,
            )?;
            return Ok(Some((traj, h.last != 0)));
        }
        Ok(None)
    }
}

/// Waits until every process of the pipeline is connected and fusion has published its prior.
fn wait_for_pipeline(bus: &Bus, config: &Config, poll: Duration) -> anyhow::Result<bool> {
    let captures = bus.captures()?;
    let measurements = bus.measurements()?;
    let frames = bus.frames()?;
    let requests = bus.plan_requests()?;
    let plans = bus.plans()?;
    let status_f = bus.status()?;
    let snapshots = bus.snapshots()?;
    let snap_sub = subscriber(&snapshots, "snapshot")?;
    let mut prior = false;
    let timeout = Duration::from_secs_f64(config.pipeline.startup_timeout_s);
    let mut last_report = Instant::now();
    wait_until(bus, poll, timeout, "every process to connect", || {
        while snap_sub.receive()?.is_some() {
            prior = true;
        }
        if last_report.elapsed() > Duration::from_secs(5) {
            last_report = Instant::now();
            tracing::info!(
                "executor: waiting for the pipeline: prior snapshot {prior}, subscribers: capture {}/2, measurements {}/2, frames {}/1, plan_request {}/1, plan {}/2, status {}/4, snapshot {}/3",
                subscribers(&captures),
                subscribers(&measurements),
                subscribers(&frames),
                subscribers(&requests),
                subscribers(&plans),
                subscribers(&status_f),
                subscribers(&snapshots)
            );
        }
        Ok(prior
            && subscribers(&captures) >= 2
            && subscribers(&measurements) >= 2
            && subscribers(&frames) >= 1
            && subscribers(&requests) >= 1
            && subscribers(&plans) >= 2
            && subscribers(&status_f) >= 4
            && subscribers(&snapshots) >= 3)
    })
}

pub fn run(args: &ExecutorArgs, config: &Config) -> anyhow::Result<Outcome> {
    let common = &args.common;
    let bus = Bus::new(&common.domain, "executor")?;
    let poll = common.poll(config);
    let ports = Ports {
        requests: stream_publisher(&bus.plan_requests()?, "plan_request")?,
        captures: stream_publisher(&bus.captures()?, "capture")?,
        status: stream_publisher(&bus.status()?, "status")?,
        plans: subscriber(&bus.plans()?, "plan")?,
    };
    if !wait_for_pipeline(&bus, config, poll)? {
        return Ok(Outcome::Interrupted);
    }
    tracing::info!("executor: pipeline up ({} clock)", common.clock.name());
    let flown = match common.clock {
        Clock::Lockstep => fly_lockstep(&bus, config, &ports, poll)?,
        Clock::Realtime => fly_realtime(&bus, config, &ports, poll, common.speed)?,
    };
    let Some((t_end, frames)) = flown else {
        return Ok(Outcome::Interrupted);
    };
    ports.status(status::DONE, 0, frames, t_end, 0.0)?;
    tracing::info!("executor: mission over at t = {t_end:.1} s after {frames} captures");
    Ok(Outcome::Done)
}

fn start_of(config: &Config) -> [f64; 3] {
    let f = &config.flight;
    [f.start_x_m, f.start_y_m, f.start_altitude_m]
}

/// Flies in simulated time, exactly as `terrain-ipp sim` does. Returns (mission time, frames).
fn fly_lockstep(
    bus: &Bus,
    config: &Config,
    ports: &Ports,
    poll: Duration,
) -> anyhow::Result<Option<(f64, u64)>> {
    let budget = config.flight.budget_s;
    let period = 1.0 / config.flight.camera_rate_hz;
    let coeffs = config.planning.polynomial_coeffs;
    let mut time = 0.0;
    let mut position = start_of(config);
    let mut frame: u64 = 0;
    let mut index: u64 = 0;
    loop {
        ports.request(index, time, position, frame, budget)?;
        let mut plan = None;
        // Planning may take long (a CMA-ES replan of the paper takes seconds): no timeout.
        while plan.is_none() {
            plan = ports.take_plan(index, coeffs)?;
            if plan.is_none() && !bus.wait(poll) {
                return Ok(None);
            }
        }
        let (trajectory, last) = plan.expect("loop ends with a plan");
        let duration = trajectory.duration();
        let mut budget_spent = false;
        for (t, p) in trajectory.sample(period)? {
            let t_abs = time + t;
            if t_abs > budget {
                budget_spent = true;
                break;
            }
            ports.capture(frame, index, t_abs, p)?;
            frame += 1;
        }
        let end = (time + duration).min(budget);
        if end >= time + duration {
            budget_spent |= time + duration >= budget;
        } else {
            budget_spent = true;
        }
        let flown_s = end - time;
        ports.status(status::PLAN_FLOWN, index, frame, time, flown_s)?;
        position = trajectory.position(flown_s);
        time += duration;
        index += 1;
        if budget_spent || last {
            return Ok(Some((time.min(budget), frame)));
        }
    }
}

/// Flies on the wall clock times `speed`; the next plan is requested when a plan starts, from
/// its end. Returns (mission time, frames).
fn fly_realtime(
    bus: &Bus,
    config: &Config,
    ports: &Ports,
    poll: Duration,
    speed: f64,
) -> anyhow::Result<Option<(f64, u64)>> {
    let budget = config.flight.budget_s;
    let period = 1.0 / config.flight.camera_rate_hz;
    let coeffs = config.planning.polynomial_coeffs;
    let t0 = Instant::now();
    let now = || t0.elapsed().as_secs_f64() * speed;
    let mut frame: u64 = 0;
    let mut index: u64 = 0;
    ports.request(0, 0.0, start_of(config), 0, budget)?;
    let mut hover_total = 0.0;
    loop {
        // Hover until the plan arrives; the waiting is charged to the budget.
        let wait_start = now();
        let plan = loop {
            if let Some(p) = ports.take_plan(index, coeffs)? {
                break Some(p);
            }
            if now() >= budget {
                break None;
            }
            if !bus.wait(poll) {
                return Ok(None);
            }
        };
        let hovered = now() - wait_start;
        hover_total += hovered;
        if hovered > 0.0 {
            ports.status(status::HOVER, index, frame, wait_start, hovered)?;
        }
        let Some((trajectory, last)) = plan else {
            return Ok(Some((budget, frame)));
        };
        let start = now();
        let duration = trajectory.duration();
        let end = (start + duration).min(budget);
        if !last && end < budget {
            ports.request(
                index + 1,
                start,
                trajectory.position(duration),
                frame,
                budget,
            )?;
        }
        let mut sites = trajectory.sample(period)?.into_iter().peekable();
        loop {
            let t = now();
            while let Some(&(ts, p)) = sites.peek() {
                if start + ts > t || start + ts > budget {
                    break;
                }
                ports.capture(frame, index, start + ts, p)?;
                frame += 1;
                sites.next();
            }
            if t >= end {
                break;
            }
            if !bus.wait(poll) {
                return Ok(None);
            }
        }
        ports.status(status::PLAN_FLOWN, index, frame, start, end - start)?;
        index += 1;
        if last || end >= budget {
            tracing::info!("executor: hovered {hover_total:.1} s waiting for plans");
            return Ok(Some((end, frame)));
        }
    }
}
