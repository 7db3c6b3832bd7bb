//! Which planner flies a mission.

use std::str::FromStr;
use terrain_planning::planner::Refiner;

/// Which planner flies the mission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PlannerChoice {
    /// Lattice search refined by CMA-ES (the paper's method).
    Cmaes,
    /// Lattice search only.
    Lattice,
    /// The lawnmower baseline.
    Coverage,
    /// Lattice search refined by the interior-point baseline.
    Ip,
    /// Lattice search refined by Bayesian optimisation.
    Bo,
    /// The RIG-tree baseline (replaces the lattice and the optimiser).
    RigTree,
}

impl PlannerChoice {
    pub const NAMES: &'static [&'static str] =
        &["cmaes", "lattice", "coverage", "ip", "bo", "rig-tree"];

    /// Every planner in the order of the paper's Table I.
    pub const TABLE_ORDER: [PlannerChoice; 6] = [
        PlannerChoice::Lattice,
        PlannerChoice::Cmaes,
        PlannerChoice::Ip,
        PlannerChoice::Bo,
        PlannerChoice::RigTree,
        PlannerChoice::Coverage,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PlannerChoice::Cmaes => "cmaes",
            PlannerChoice::Lattice => "lattice",
            PlannerChoice::Coverage => "coverage",
            PlannerChoice::Ip => "ip",
            PlannerChoice::Bo => "bo",
            PlannerChoice::RigTree => "rig-tree",
        }
    }

    /// The name of the paper's Table I.
    pub fn label(self) -> &'static str {
        match self {
            PlannerChoice::Cmaes => "CMA-ES",
            PlannerChoice::Lattice => "Lattice",
            PlannerChoice::Coverage => "Coverage",
            PlannerChoice::Ip => "IP",
            PlannerChoice::Bo => "BO",
            PlannerChoice::RigTree => "RIG-tree",
        }
    }

    /// The optimiser after the lattice search, for the planners that search the lattice.
    pub fn refiner(self) -> Option<Refiner> {
        match self {
            PlannerChoice::Lattice => Some(Refiner::None),
            PlannerChoice::Cmaes => Some(Refiner::Cmaes),
            PlannerChoice::Ip => Some(Refiner::InteriorPoint),
            PlannerChoice::Bo => Some(Refiner::Bayes),
            PlannerChoice::Coverage | PlannerChoice::RigTree => None,
        }
    }
}

impl FromStr for PlannerChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cmaes" => Ok(Self::Cmaes),
            "lattice" => Ok(Self::Lattice),
            "coverage" => Ok(Self::Coverage),
            "ip" => Ok(Self::Ip),
            "bo" => Ok(Self::Bo),
            "rig-tree" => Ok(Self::RigTree),
            other => Err(format!(
                "unknown planner `{other}`; expected one of: {}",
                Self::NAMES.join(", ")
            )),
        }
    }
}
