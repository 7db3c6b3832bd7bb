//! Mission policy: which planner flies, its settings from the config, one plan step, the budget
//! cut, the flown path's sampling, the coverage plan, the time averages and whether the vehicle
//! can fly a plan. The in-process mission (`terrain-ipp sim`), the planner process and the
//! executor all call these, so each rule is written once.

pub mod average;
pub mod coverage;
pub mod feasibility;
pub mod field;
pub mod flight;
pub mod planner_choice;
pub mod settings;
pub mod step;

pub use average::{time_average, time_averaged_curve};
pub use coverage::{coverage_plan, coverage_waypoints};
pub use flight::{Captures, PathSampler, PlanEnd, TRAJECTORY_HZ, captures, plan_end};
pub use planner_choice::PlannerChoice;
pub use settings::{
    flight_bounds, plan_seed, replan_settings, rig_tree_settings, trajectory_options,
};
pub use step::{PlanStep, StepError, plan_step};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_order_hold_average_by_hand() {
        // Samples at t = 0 (value 4) and t = 0.25 (value 2), averaged on 0:0.1:0.5:
        // ticks 0, 0.1, 0.2 hold 4; 0.3, 0.4, 0.5 hold 2 -> (3*4 + 3*2) / 6 = 3.
        let s = [(0.0, 4.0), (0.25, 2.0)];
        assert!((time_average(&s, 0.5, 0.1) - 3.0).abs() < 1e-12);
        // Ticks before the first sample are left out: first sample at 0.2 -> ticks 0.2..0.5.
        let s = [(0.2, 1.0), (0.35, 5.0)];
        // 0.2: 1, 0.3: 1, 0.4: 5, 0.5: 5 -> 3.
        assert!((time_average(&s, 0.5, 0.1) - 3.0).abs() < 1e-12);
        assert!(time_average(&[], 1.0, 0.1).is_nan());
    }

    #[test]
    fn planner_names_parse_and_bad_names_say_what_is_valid() {
        assert_eq!("cmaes".parse::<PlannerChoice>(), Ok(PlannerChoice::Cmaes));
        let e = "rrt".parse::<PlannerChoice>().unwrap_err();
        assert!(
            e.contains("`rrt`") && e.contains("cmaes, lattice, coverage, ip, bo, rig-tree"),
            "{e}"
        );
        for name in PlannerChoice::NAMES {
            let p: PlannerChoice = name.parse().unwrap();
            assert_eq!(p.name(), *name);
            assert!(PlannerChoice::TABLE_ORDER.contains(&p));
        }
    }

    #[test]
    fn plan_seeds_differ_and_repeat() {
        assert_eq!(plan_seed(1, 2), plan_seed(1, 2));
        assert_ne!(plan_seed(1, 2), plan_seed(1, 3));
        assert_ne!(plan_seed(1, 2), plan_seed(2, 2));
    }
}
