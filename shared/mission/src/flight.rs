//! Flying one plan against the budget: where the captures fall, where the budget cuts the plan,
//! and the flown path on the recorded clock. `sim`, the executor and the recorder all call these.

use terrain_planning::trajectory::{Trajectory, TrajectoryError};

/// Samples per second of the recorded flown path (`trajectory.csv`).
pub const TRAJECTORY_HZ: f64 = 10.0;

/// The captures of a plan started at mission time `start_s`: (mission time, position) at the
/// camera `period_s`, up to the budget.
#[derive(Debug, Clone)]
pub struct Captures {
    pub sites: Vec<(f64, [f64; 3])>,
    /// A capture fell after the budget and was dropped.
    pub cut: bool,
}

/// The capture sites of `trajectory` flown from `start_s`, those after `budget_s` dropped.
pub fn captures(
    trajectory: &Trajectory,
    start_s: f64,
    period_s: f64,
    budget_s: f64,
) -> Result<Captures, TrajectoryError> {
    let mut sites = Vec::new();
    let mut cut = false;
    for (t, p) in trajectory.sample(period_s)? {
        let t_abs = start_s + t;
        if t_abs > budget_s {
            cut = true;
            break;
        }
        sites.push((t_abs, p));
    }
    Ok(Captures { sites, cut })
}

/// How a plan ends against the budget.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanEnd {
    /// Mission time at which the flight of this plan stops.
    pub end_s: f64,
    /// How long the plan was flown (shorter than its duration when the budget cut it).
    pub flown_s: f64,
    /// The mission is over after this plan.
    pub budget_spent: bool,
}

/// The budget cut of a plan of `duration_s` started at `start_s`; `captures_cut` says a capture
/// was dropped for falling after the budget.
pub fn plan_end(start_s: f64, duration_s: f64, budget_s: f64, captures_cut: bool) -> PlanEnd {
    let end_s = (start_s + duration_s).min(budget_s);
    let budget_spent = if end_s >= start_s + duration_s {
        captures_cut || start_s + duration_s >= budget_s
    } else {
        true
    };
    PlanEnd {
        end_s,
        flown_s: end_s - start_s,
        budget_spent,
    }
}

/// The flown path on global ticks of [`TRAJECTORY_HZ`], plan after plan.
#[derive(Debug, Clone, Default)]
pub struct PathSampler {
    next_tick: u64,
    /// (mission time, position) of every tick so far.
    pub path: Vec<(f64, [f64; 3])>,
}

impl PathSampler {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds the ticks up to `end_s` of `trajectory`, which started at mission time `start_s`.
    pub fn extend(&mut self, trajectory: &Trajectory, start_s: f64, end_s: f64) {
        while (self.next_tick as f64) / TRAJECTORY_HZ <= end_s + 1e-9 {
            let t_abs = self.next_tick as f64 / TRAJECTORY_HZ;
            self.path
                .push((t_abs, trajectory.position(t_abs - start_s)));
            self.next_tick += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plan_inside_the_budget_is_flown_whole() {
        let e = plan_end(10.0, 5.0, 100.0, false);
        assert_eq!(e.end_s, 15.0);
        assert_eq!(e.flown_s, 5.0);
        assert!(!e.budget_spent);
    }

    #[test]
    fn the_budget_cuts_a_plan_that_runs_over() {
        let e = plan_end(90.0, 20.0, 100.0, true);
        assert_eq!(e.end_s, 100.0);
        assert_eq!(e.flown_s, 10.0);
        assert!(e.budget_spent);
    }

    #[test]
    fn a_plan_ending_on_the_budget_spends_it() {
        let e = plan_end(90.0, 10.0, 100.0, false);
        assert_eq!(e.flown_s, 10.0);
        assert!(e.budget_spent);
    }
}
