//! The simulated vehicle: the plan's own positions are the vehicle's, in lockstep (simulated
//! time, exactly as `terrain-ipp sim`) or on the wall clock.

use super::{Ended, Exec, Phase, unix_ns};
use terrain_config::Config;
use terrain_msgs::status;

/// Flies in simulated time, exactly as `terrain-ipp sim` does. Returns (mission time, frames).
pub(super) fn fly_lockstep(config: &Config, exec: &mut Exec) -> anyhow::Result<Ended> {
    let budget = config.flight.budget_s;
    let period = 1.0 / config.flight.camera_rate_hz;
    let coeffs = config.planning.polynomial_coeffs;
    loop {
        let plan = match exec.flight.phase.clone() {
            Phase::Done => return Ok(Ended::budget(exec.flight.time, exec.flight.frame)),
            Phase::Flying {
                plan,
                start,
                first_frame,
            } => {
                // Resumed mid-plan: fly it again from its start (same frames).
                exec.flight.time = start;
                exec.flight.frame = first_frame;
                plan
            }
            Phase::Waiting => {
                let (index, time, position) =
                    (exec.flight.index, exec.flight.time, exec.flight.position);
                exec.save()?;
                exec.request(index, time, position, budget)?;
                // Planning may take long (a CMA-ES replan of the paper takes seconds): no timeout.
                let plan = loop {
                    exec.service()?;
                    if let Some(p) = exec.take_plan(index, coeffs)? {
                        break p;
                    }
                    if !exec.node.wait() {
                        return Ok(exec.interrupted());
                    }
                };
                exec.flight.phase = Phase::Flying {
                    plan: plan.clone(),
                    start: time,
                    first_frame: exec.flight.frame,
                };
                exec.save()?;
                plan
            }
        };
        let trajectory = plan.trajectory()?;
        let index = plan.index;
        let time = exec.flight.time;
        let duration = trajectory.duration();
        let sites = terrain_mission::captures(&trajectory, time, period, budget)?;
        for &(t_abs, p) in &sites.sites {
            let frame = exec.flight.frame;
            exec.capture(frame, index, t_abs, p)?;
            exec.flight.frame += 1;
        }
        let end = terrain_mission::plan_end(time, duration, budget, sites.cut);
        let (flown_s, budget_spent) = (end.flown_s, end.budget_spent);
        let frame = exec.flight.frame;
        exec.status(status::PLAN_FLOWN, index, frame, time, flown_s)?;
        exec.flight.position = trajectory.position(flown_s);
        exec.flight.time += duration;
        exec.flight.index += 1;
        if budget_spent || plan.last {
            let t_end = exec.flight.time.min(budget);
            return Ok(Ended::budget(t_end, frame));
        }
        exec.flight.phase = Phase::Waiting;
    }
}

/// Flies on the wall clock times `speed`; the next plan is requested when a plan starts, from
/// its end. Returns (mission time, frames).
pub(super) fn fly_realtime(
    config: &Config,
    exec: &mut Exec,
    speed: f64,
    restored: bool,
) -> anyhow::Result<Ended> {
    let budget = config.flight.budget_s;
    let period = 1.0 / config.flight.camera_rate_hz;
    let coeffs = config.planning.polynomial_coeffs;
    if !restored {
        exec.flight.origin_unix_ns = unix_ns();
    }
    let origin = exec.flight.origin_unix_ns;
    // The mission clock survives a restart: it is the wall clock since the mission began.
    let now = move || unix_ns().saturating_sub(origin) as f64 * 1e-9 * speed;
    match exec.flight.phase.clone() {
        Phase::Done => return Ok(Ended::budget(exec.flight.time, exec.flight.frame)),
        Phase::Flying { plan, start, .. } if restored => {
            // The plan was cut by the crash: record how far it got; hold the last position.
            let flown = (exec.flight.time - start).max(0.0);
            let frame = exec.flight.frame;
            exec.status(status::PLAN_FLOWN, plan.index, frame, start, flown)?;
            exec.flight.index = plan.index + 1;
            let t = now().min(budget);
            exec.flight.time = t;
            tracing::info!(
                "executor: restarted during plan {}: holding at {:?} from t = {t:.1} s until plan {} arrives",
                plan.index,
                exec.flight.position,
                exec.flight.index
            );
            let (i, p) = (exec.flight.index, exec.flight.position);
            exec.request(i, t, p, budget)?;
        }
        Phase::Waiting | Phase::Flying { .. } => {
            let (i, p) = (exec.flight.index, exec.flight.position);
            let t = if restored { now().min(budget) } else { 0.0 };
            exec.request(i, t, p, budget)?;
        }
    }
    exec.flight.phase = Phase::Waiting;
    exec.save()?;
    loop {
        let index = exec.flight.index;
        // Hover until the plan arrives; the waiting is charged to the budget.
        let wait_start = now();
        let plan = loop {
            exec.service()?;
            if let Some(p) = exec.take_plan(index, coeffs)? {
                break Some(p);
            }
            if now() >= budget {
                break None;
            }
            if !exec.node.wait() {
                return Ok(exec.interrupted());
            }
        };
        let hovered = now() - wait_start;
        exec.flight.hover_total += hovered;
        if hovered > 0.0 {
            let frame = exec.flight.frame;
            exec.status(status::HOVER, index, frame, wait_start, hovered)?;
        }
        let Some(plan) = plan else {
            return Ok(Ended::budget(budget, exec.flight.frame));
        };
        let trajectory = plan.trajectory()?;
        let start = now();
        let duration = trajectory.duration();
        let end = (start + duration).min(budget);
        exec.flight.phase = Phase::Flying {
            plan: plan.clone(),
            start,
            first_frame: exec.flight.frame,
        };
        exec.flight.time = start;
        exec.save()?;
        if !plan.last && end < budget {
            exec.request(index + 1, start, trajectory.position(duration), budget)?;
        }
        let mut sites = trajectory.sample(period)?.into_iter().peekable();
        loop {
            exec.service()?;
            let t = now();
            while let Some(&(ts, p)) = sites.peek() {
                if start + ts > t || start + ts > budget {
                    break;
                }
                let frame = exec.flight.frame;
                exec.capture(frame, index, start + ts, p)?;
                exec.flight.frame += 1;
                exec.flight.time = start + ts;
                exec.flight.position = p;
                exec.save()?;
                sites.next();
            }
            if t >= end {
                break;
            }
            if !exec.node.wait() {
                return Ok(exec.interrupted());
            }
        }
        let frame = exec.flight.frame;
        exec.status(status::PLAN_FLOWN, index, frame, start, end - start)?;
        exec.flight.index += 1;
        exec.flight.position = trajectory.position(end - start);
        exec.flight.time = end;
        exec.flight.phase = Phase::Waiting;
        exec.save()?;
        if plan.last || end >= budget {
            tracing::info!(
                "executor: hovered {:.1} s waiting for plans",
                exec.flight.hover_total
            );
            return Ok(Ended::budget(end, frame));
        }
    }
}
