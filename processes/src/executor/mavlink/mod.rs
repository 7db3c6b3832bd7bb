//! The MAVLink vehicle: plans are flown by a PX4 or ArduPilot autopilot through a stream of
//! SET_POSITION_TARGET_LOCAL_NED setpoints, on the wall clock, and every capture carries the
//! position the autopilot reported at that instant.
//!
//! The pilot always wins. The mission starts when the vehicle enters OFFBOARD (PX4) or GUIDED
//! (ArduPilot); until then the executor streams a hold at the vehicle's position (PX4 accepts
//! OFFBOARD only over a live stream) and switches modes itself only with
//! `mavlink.take_control`. Mode left: no setpoint from the next tick, the mission pauses, and it
//! goes on (planned again from where the vehicle is) if the mode comes back within
//! `mavlink.resume_s`. Heartbeats lost for `mavlink.link_timeout_s`: the stream stops (the
//! autopilot's own failsafe acts) and the mission waits `mavlink.reconnect_s` for the link.

mod vehicle;

use super::{Ended, Exec, Phase, StoredPlan, Tally, unix_ns};
use std::time::{Duration, Instant};
use terrain_config::{Config, MavlinkConfig};
use terrain_link::Autopilot;
use terrain_mission::feasibility::{self, Limits};
use terrain_msgs::{ending, status};
use terrain_planning::trajectory::{Trajectory, TrajectoryOptions};
use vehicle::Vehicle;

/// After the pilot took a PX4 over, the stream stays silent this long before a hold at the
/// vehicle's own position resumes (PX4 ignores it outside OFFBOARD; it lets the pilot hand back).
const PX4_HANDBACK_QUIET_S: f64 = 1.0;

/// At the end (budget, Ctrl-C) a hold is streamed this long before the stream stops.
const FINAL_HOLD_S: f64 = 1.0;

/// How long the end waits for the position reports its last captures need.
const LAST_REPORTS_S: f64 = 1.0;

/// A plan that starts farther than this from the hold point (a coverage pattern starts at its
/// corner, wherever the vehicle is) is preceded by a transit leg to its start.
const TRANSIT_MIN_M: f64 = 0.25;

enum State {
    /// Waiting for plan `plan` while holding at `at`.
    Holding { at: [f64; 3], since: f64 },
    /// Flying from the hold point to the start of `plan` (which then starts).
    Transit {
        plan: StoredPlan,
        trajectory: Trajectory,
        transit: Trajectory,
        start: f64,
    },
    /// Flying `plan` (already slowed if it had to be) since mission time `start`.
    Flying {
        plan: StoredPlan,
        trajectory: Trajectory,
        start: f64,
    },
    /// Not commanding: the pilot has the vehicle, or the link is down.
    Paused {
        cause: u32,
        since: f64,
        /// When the link came back (a link-lost pause).
        link_back: Option<f64>,
    },
}

/// How waiting for the commanded mode ended.
enum Engage {
    /// The mission (re)starts, holding here.
    Holding([f64; 3]),
    Interrupted,
    BudgetSpent,
}

/// A camera shot or a tracking sample waiting for the position report of its instant.
struct Pending {
    t: f64,
    plan: u64,
    planned: Option<[f64; 3]>,
}

struct Flight<'a> {
    exec: &'a mut Exec,
    vehicle: Vehicle,
    config: &'a Config,
    link: &'a MavlinkConfig,
    limits: Limits,
    origin_s: f64,
    state: State,
    /// Next capture instant (mission time).
    next_capture: f64,
    pending: Vec<Pending>,
    last_heartbeat_sent: Option<Instant>,
    /// The setpoint clock: ticks at a fixed rate, whatever each cycle took.
    next_tick: Instant,
}

fn now_unix_s() -> f64 {
    unix_ns() as f64 * 1e-9
}

/// Flies the mission through the autopilot. Returns how it ended.
pub(super) fn fly(config: &Config, exec: &mut Exec, restored: bool) -> anyhow::Result<Ended> {
    if let Phase::Done = exec.flight.phase {
        // Restarted after the end: the ending is on record.
        let ended = exec
            .statuses
            .iter()
            .find(|s| s.kind == status::DONE)
            .map_or(ending::BUDGET, |s| s.value as u32);
        return Ok(Ended {
            t: exec.flight.time,
            frames: exec.flight.frame,
            ended,
        });
    }
    let link = &config.mavlink;
    let tally: Tally = exec.flight.tally;
    let vehicle = Vehicle::open(link, tally)?;
    let mut f = Flight {
        exec,
        vehicle,
        config,
        link,
        limits: Limits::from_config(config),
        origin_s: 0.0,
        state: State::Holding {
            at: [0.0; 3],
            since: 0.0,
        },
        next_capture: 0.0,
        pending: Vec::new(),
        last_heartbeat_sent: None,
        next_tick: Instant::now(),
    };
    let engaged = match f.engage(restored)? {
        Engage::Holding(at) => at,
        Engage::Interrupted => return Ok(f.exec.interrupted()),
        Engage::BudgetSpent => {
            let budget = config.flight.budget_s;
            tracing::warn!("executor: the budget ran out before the vehicle was commanded again");
            return Ok(Ended {
                t: budget,
                frames: f.exec.flight.frame,
                ended: ending::BUDGET,
            });
        }
    };
    f.run(engaged, restored)
}

impl Flight<'_> {
    fn tick(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.link.setpoint_hz)
    }

    fn mission_time(&self) -> f64 {
        now_unix_s() - self.origin_s
    }

    /// The end of this cycle: the next tick of the setpoint clock.
    fn next_deadline(&mut self) -> Instant {
        let tick = self.tick();
        self.next_tick += tick;
        let now = Instant::now();
        if self.next_tick + tick < now {
            // A long stall (a slow disk, a suspended process): start the clock again.
            self.next_tick = now + tick;
        }
        self.next_tick
    }

    /// One cycle: our heartbeat, the peers, the link until the next tick. False on a signal.
    fn cycle(&mut self, deadline: Instant) -> anyhow::Result<bool> {
        if self
            .last_heartbeat_sent
            .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
        {
            self.vehicle.heartbeat()?;
            self.last_heartbeat_sent = Some(Instant::now());
        }
        self.exec.service()?;
        let go_on = self.exec.node.wait_at_most(Duration::from_millis(1));
        self.vehicle.pump_until(deadline)?;
        self.exec.flight.tally = self.vehicle.tally;
        Ok(go_on)
    }

    fn link_up(&self) -> bool {
        self.vehicle
            .link_up(Duration::from_secs_f64(self.link.link_timeout_s))
    }

    /// A start point for a plan: the reported position, inside the flight bounds.
    fn start_from(&self, p: [f64; 3]) -> [f64; 3] {
        let f = &self.config.flight;
        [
            p[0].clamp(f.x_min_m, f.x_max_m),
            p[1].clamp(f.y_min_m, f.y_max_m),
            p[2].clamp(f.altitude_min_m, f.altitude_max_m),
        ]
    }

    /// Waits for the autopilot, streams a hold, and waits for the commanded mode (asking for
    /// it with take_control). A restarted executor waits at most until the budget is spent.
    fn engage(&mut self, restored: bool) -> anyhow::Result<Engage> {
        let mut last_log = Instant::now() - Duration::from_secs(10);
        let mut last_ask: Option<Instant> = None;
        let mut hold: Option<[f64; 3]> = None;
        loop {
            let deadline = self.next_deadline();
            if !self.cycle(deadline)? {
                return Ok(Engage::Interrupted);
            }
            let origin = self.exec.flight.origin_unix_ns as f64 * 1e-9;
            if restored && now_unix_s() - origin >= self.config.flight.budget_s {
                return Ok(Engage::BudgetSpent);
            }
            let Some(here) = self.vehicle.latest() else {
                if last_log.elapsed() > Duration::from_secs(5) {
                    last_log = Instant::now();
                    tracing::info!(
                        "executor: waiting for the autopilot on {} (heartbeat {}, position {})",
                        self.link.url,
                        self.link_up(),
                        self.vehicle.latest().is_some()
                    );
                }
                continue;
            };
            if !self.link_up() {
                continue;
            }
            let f = &self.config.flight;
            let on_ground = here[2] < f.altitude_min_m;
            let at = *hold.get_or_insert(if on_ground && self.link.take_control {
                [here[0], here[1], f.start_altitude_m]
            } else {
                here
            });
            self.vehicle.setpoint(at, [0.0; 3], [0.0; 3])?;
            if self.vehicle.commanded() {
                let t = now_unix_s();
                if restored {
                    self.origin_s = self.exec.flight.origin_unix_ns as f64 * 1e-9;
                } else {
                    self.origin_s = t;
                    self.exec.flight.origin_unix_ns = unix_ns();
                }
                tracing::info!(
                    "executor: vehicle in {} at {:?}: mission {} at t = {:.1} s",
                    self.vehicle.mode_name(),
                    here,
                    if restored { "resumes" } else { "starts" },
                    self.mission_time()
                );
                return Ok(Engage::Holding(at));
            }
            if self.link.take_control
                && last_ask.is_none_or(|t| t.elapsed() > Duration::from_secs(1))
            {
                last_ask = Some(Instant::now());
                let climb = f.start_altitude_m - here[2];
                self.vehicle.take_control(on_ground, climb)?;
            } else if last_log.elapsed() > Duration::from_secs(5) {
                last_log = Instant::now();
                tracing::info!(
                    "executor: holding at {at:?}, vehicle in {}: switch to {} to start",
                    self.vehicle.mode_name(),
                    match self.vehicle.peer.map(|p| p.autopilot) {
                        Some(Autopilot::ArduPilot) => "GUIDED",
                        _ => "OFFBOARD",
                    }
                );
            }
        }
    }

    /// Asks for the next plan from `at` and holds there until it comes.
    fn hold_for_plan(&mut self, at: [f64; 3]) -> anyhow::Result<()> {
        let t = self.mission_time();
        let index = self.exec.flight.index;
        let start = self.start_from(at);
        self.exec.flight.phase = Phase::Waiting;
        self.exec.flight.position = start;
        self.exec.flight.time = t;
        self.exec.save()?;
        self.exec
            .request(index, t, start, self.config.flight.budget_s)?;
        self.state = State::Holding { at, since: t };
        Ok(())
    }

    fn run(mut self, engaged: [f64; 3], restored: bool) -> anyhow::Result<Ended> {
        let budget = self.config.flight.budget_s;
        let period = 1.0 / self.config.flight.camera_rate_hz;
        if restored {
            // Plans asked for before the restart were planned from elsewhere: skip them.
            self.exec.flight.index = match &self.exec.flight.phase {
                Phase::Flying { plan, .. } => plan.index + 2,
                Phase::Waiting => self.exec.flight.index + 1,
                Phase::Done => self.exec.flight.index,
            };
        }
        let t0 = self.mission_time();
        self.next_capture = (t0 / period).ceil() * period;
        self.hold_for_plan(engaged)?;
        loop {
            let deadline = self.next_deadline();
            if !self.cycle(deadline)? {
                return self.finish(ending::INTERRUPTED, true);
            }
            let t = self.mission_time();
            self.resolve_pending()?;
            if t >= budget {
                return self.finish(ending::BUDGET, true);
            }
            if let Some(e) = self.supervise(t)? {
                return self.finish(e, false);
            }
            if let State::Paused { .. } = self.state {
                continue;
            }
            let (planned, plan) = match self.step_plan(t)? {
                Some(x) => x,
                None => return self.finish(ending::BUDGET, true),
            };
            self.vehicle.setpoint(planned[0], planned[1], planned[2])?;
            self.pending.push(Pending {
                t,
                plan,
                planned: Some(planned[0]),
            });
            while self.next_capture <= t {
                let tc = self.next_capture;
                self.next_capture += period;
                self.vehicle.trigger_camera(self.link.camera_trigger)?;
                self.pending.push(Pending {
                    t: tc,
                    plan,
                    planned: None,
                });
            }
        }
    }

    /// Pauses on a mode change or a lost link, resumes when both are back; Some(ending) when a
    /// pause outlasted its limit.
    fn supervise(&mut self, t: f64) -> anyhow::Result<Option<u32>> {
        let up = self.link_up();
        let commanded = up && self.vehicle.commanded();
        if let State::Paused {
            cause,
            since,
            link_back,
        } = &mut self.state
        {
            let (cause, since) = (*cause, *since);
            if commanded {
                let paused = t - since;
                tracing::info!(
                    "executor: vehicle back in {} after {paused:.1} s: planning again from where it is",
                    self.vehicle.mode_name()
                );
                let frames = self.exec.flight.frame;
                self.exec.status(status::RESUMED, 0, frames, t, paused)?;
                let here = self.vehicle.latest().unwrap_or(self.exec.flight.position);
                let period = 1.0 / self.config.flight.camera_rate_hz;
                self.next_capture = (t / period).ceil() * period;
                self.hold_for_plan(here)?;
                return Ok(None);
            }
            if cause == ending::LINK_LOST && up && link_back.is_none() {
                tracing::info!("executor: link back after {:.1} s", t - since);
                *link_back = Some(t);
            }
            let expired = match (cause, *link_back) {
                (ending::LINK_LOST, None) => t - since > self.link.reconnect_s,
                (ending::LINK_LOST, Some(back)) => t - back > self.link.resume_s,
                _ => t - since > self.link.resume_s,
            };
            if expired {
                return Ok(Some(cause));
            }
            self.offer_handback(cause, t - since)?;
            return Ok(None);
        }
        let cause = if !up {
            tracing::warn!(
                "executor: no heartbeat for {} s: link lost, setpoints stopped",
                self.link.link_timeout_s
            );
            self.vehicle.tally.link_losses += 1;
            ending::LINK_LOST
        } else if !commanded {
            tracing::warn!(
                "executor: the pilot switched to {}: setpoints stopped, mission paused",
                self.vehicle.mode_name()
            );
            self.vehicle.tally.pilot_takeovers += 1;
            ending::PILOT
        } else {
            return Ok(None);
        };
        self.cut_plan(t)?;
        // A plan asked for before the pause starts where the vehicle no longer is: skip it.
        if let Some(r) = self.exec.last_request {
            self.exec.flight.index = self.exec.flight.index.max(r.plan + 1);
        }
        let frames = self.exec.flight.frame;
        self.exec
            .status(status::PAUSED, 0, frames, t, cause as f64)?;
        self.state = State::Paused {
            cause,
            since: t,
            link_back: None,
        };
        // Whatever was requested is void: the next plan starts where the vehicle will be.
        self.exec.flight.phase = Phase::Waiting;
        self.exec.save()?;
        Ok(None)
    }

    /// While paused, a PX4 can only be handed back over a live stream: after a quiet second,
    /// stream a hold at the vehicle's own position (ignored outside OFFBOARD). With
    /// take_control, a vehicle whose link came back is also asked for the mode again.
    fn offer_handback(&mut self, cause: u32, paused_s: f64) -> anyhow::Result<()> {
        if !self.link_up() {
            return Ok(());
        }
        let Some(here) = self.vehicle.latest() else {
            return Ok(());
        };
        let px4 = self
            .vehicle
            .peer
            .is_some_and(|p| p.autopilot == Autopilot::Px4);
        if px4 && paused_s > PX4_HANDBACK_QUIET_S {
            self.vehicle.setpoint(here, [0.0; 3], [0.0; 3])?;
        }
        if cause == ending::LINK_LOST && self.link.take_control {
            self.vehicle.take_control(false, 0.0)?;
        }
        Ok(())
    }

    /// The setpoint (position, velocity, acceleration) and plan of this instant; takes plans
    /// as they arrive. None when the last plan is flown.
    fn step_plan(&mut self, t: f64) -> anyhow::Result<Option<([[f64; 3]; 3], u64)>> {
        let budget = self.config.flight.budget_s;
        if let State::Holding { at, since } = self.state {
            let index = self.exec.flight.index;
            let coeffs = self.config.planning.polynomial_coeffs;
            let Some(plan) = self.exec.take_plan(index, coeffs)? else {
                return Ok(Some(([at, [0.0; 3], [0.0; 3]], index)));
            };
            let hovered = t - since;
            self.exec.flight.hover_total += hovered;
            let frames = self.exec.flight.frame;
            self.exec
                .status(status::HOVER, index, frames, since, hovered)?;
            let trajectory = plan.trajectory()?;
            let check = feasibility::check(&trajectory, &self.limits);
            if let Some((tp, p)) = check.leaves_bounds {
                tracing::warn!(
                    "executor: plan {index} leaves the flight bounds at {p:?} ({tp:.1} s in): not flown; holding and planning again"
                );
                self.exec
                    .status(status::PLAN_REFUSED, index, frames, t, tp)?;
                self.exec.flight.index += 1;
                let here = self.vehicle.latest().unwrap_or(at);
                self.hold_for_plan(here)?;
                return Ok(Some(([at, [0.0; 3], [0.0; 3]], index)));
            }
            let trajectory = if check.time_scale > 1.0 {
                tracing::info!(
                    "executor: plan {index} exceeds the speed or acceleration limit: flown {:.2}x slower",
                    check.time_scale
                );
                self.exec
                    .status(status::PLAN_SLOWED, index, frames, t, check.time_scale)?;
                trajectory.time_scaled(check.time_scale)
            } else {
                trajectory
            };
            let transit = self.transit(at, &plan, &trajectory)?;
            let end = t + trajectory.duration() + transit.as_ref().map_or(0.0, |x| x.duration());
            if !plan.last && end < budget {
                let to = trajectory.position(trajectory.duration());
                self.exec.request(index + 1, t, to, budget)?;
            }
            match transit {
                Some(transit) => {
                    self.state = State::Transit {
                        plan,
                        trajectory,
                        transit,
                        start: t,
                    }
                }
                None => self.start_plan(plan, trajectory, t)?,
            }
        }
        if let State::Transit { transit, start, .. } = &self.state {
            let tau = t - start;
            if tau < transit.duration() {
                let point = [
                    transit.position(tau),
                    transit.velocity(tau),
                    transit.acceleration(tau),
                ];
                return Ok(Some((point, self.exec.flight.index)));
            }
            let placeholder = State::Holding {
                at: [0.0; 3],
                since: t,
            };
            if let State::Transit {
                plan, trajectory, ..
            } = std::mem::replace(&mut self.state, placeholder)
            {
                self.start_plan(plan, trajectory, t)?;
            }
        }
        let State::Flying {
            plan,
            trajectory,
            start,
        } = &self.state
        else {
            return Ok(None);
        };
        let tau = t - start;
        let duration = trajectory.duration();
        if tau < duration {
            let point = [
                trajectory.position(tau),
                trajectory.velocity(tau),
                trajectory.acceleration(tau),
            ];
            return Ok(Some((point, plan.index)));
        }
        let (index, last, start) = (plan.index, plan.last, *start);
        let end = trajectory.position(duration);
        let frames = self.exec.flight.frame;
        self.exec
            .status(status::PLAN_FLOWN, index, frames, start, duration)?;
        self.exec.flight.index = index + 1;
        self.exec.flight.position = end;
        if last {
            return Ok(None);
        }
        // The next plan was asked for when this one started.
        self.exec.flight.phase = Phase::Waiting;
        self.exec.flight.time = t;
        self.exec.save()?;
        self.state = State::Holding { at: end, since: t };
        Ok(Some(([end, [0.0; 3], [0.0; 3]], index)))
    }

    /// Records the plan being flown as flown up to `t` (a pause or the end cut it).
    fn cut_plan(&mut self, t: f64) -> anyhow::Result<()> {
        if let State::Flying { plan, start, .. } = &self.state {
            let (index, start) = (plan.index, *start);
            let frames = self.exec.flight.frame;
            self.exec
                .status(status::PLAN_FLOWN, index, frames, start, t - start)?;
            self.exec.flight.index = index + 1;
        }
        Ok(())
    }

    fn start_plan(
        &mut self,
        plan: StoredPlan,
        trajectory: Trajectory,
        t: f64,
    ) -> anyhow::Result<()> {
        self.exec.flight.phase = Phase::Flying {
            plan: plan.clone(),
            start: t,
            first_frame: self.exec.flight.frame,
        };
        self.exec.flight.time = t;
        self.exec.save()?;
        self.state = State::Flying {
            plan,
            trajectory,
            start: t,
        };
        Ok(())
    }

    /// A rest-to-rest leg from `at` to the start of `plan`, within the limits; None when the
    /// plan starts where the vehicle holds.
    fn transit(
        &self,
        at: [f64; 3],
        plan: &StoredPlan,
        trajectory: &Trajectory,
    ) -> anyhow::Result<Option<Trajectory>> {
        let to = trajectory.position(0.0);
        let gap = (0..3).map(|k| (to[k] - at[k]).powi(2)).sum::<f64>().sqrt();
        if gap <= TRANSIT_MIN_M {
            return Ok(None);
        }
        let opts = TrajectoryOptions {
            coeffs: plan.coeffs as usize,
            derivative: plan.derivative as usize,
            ..terrain_mission::trajectory_options(self.config)
        };
        let leg = Trajectory::through(&[at, to], &opts)?;
        let scale = feasibility::check(&leg, &self.limits).time_scale;
        let leg = if scale > 1.0 {
            leg.time_scaled(scale)
        } else {
            leg
        };
        tracing::info!(
            "executor: plan {} starts {gap:.1} m from the vehicle: {:.1} s transit to its start first",
            plan.index,
            leg.duration()
        );
        Ok(Some(leg))
    }

    /// Sends the captures and tracking samples whose instant the position reports now cover.
    fn resolve_pending(&mut self) -> anyhow::Result<()> {
        let origin = self.origin_s;
        let mut keep = Vec::with_capacity(self.pending.len());
        for p in std::mem::take(&mut self.pending) {
            let Some(reported) = self.vehicle.position_at(origin + p.t) else {
                keep.push(p);
                continue;
            };
            match p.planned {
                Some(planned) => self.exec.track(p.plan, p.t, planned, reported)?,
                None => {
                    let frame = self.exec.flight.frame;
                    self.exec.capture(frame, p.plan, p.t, reported)?;
                    self.exec.flight.frame += 1;
                    self.exec.flight.time = p.t;
                    self.exec.save()?;
                }
            }
        }
        self.pending = keep;
        Ok(())
    }

    /// Ends the flight: holds a moment where the vehicle is (unless the pilot or the failsafe
    /// has it), stops the stream, and sends what the last reports allow.
    fn finish(mut self, ended: u32, hold: bool) -> anyhow::Result<Ended> {
        let t = self.mission_time().min(self.config.flight.budget_s);
        self.cut_plan(t)?;
        let here = self.vehicle.latest();
        let commanded = self.link_up() && self.vehicle.commanded();
        let until = Instant::now() + Duration::from_secs_f64(FINAL_HOLD_S.max(LAST_REPORTS_S));
        let hold_until = Instant::now() + Duration::from_secs_f64(FINAL_HOLD_S);
        while Instant::now() < until && !self.pending.is_empty() || Instant::now() < hold_until {
            if let (true, true, Some(h)) = (hold, commanded, here)
                && Instant::now() < hold_until
            {
                self.vehicle.setpoint(h, [0.0; 3], [0.0; 3])?;
            }
            let deadline = self.next_deadline();
            // A second signal during the final hold ends it at once.
            if !self.cycle(deadline)? {
                break;
            }
            // Captures after the end are not part of the mission; tracking samples are kept.
            self.pending.retain(|p| p.t <= t);
            self.resolve_pending()?;
        }
        if !self.pending.is_empty() {
            tracing::warn!(
                "executor: {} captures or samples had no position report; dropped",
                self.pending.len()
            );
        }
        if let Some(h) = here {
            self.exec.flight.position = h;
        }
        self.exec.flight.tally = self.vehicle.tally;
        Ok(Ended {
            t,
            frames: self.exec.flight.frame,
            ended,
        })
    }
}
