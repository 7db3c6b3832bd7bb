//! The start point and box every optimiser is given, and the one error type of their options.

use std::fmt;

use thiserror::Error;

/// Errors in an optimiser's options or in the use of the CMA-ES ask/tell interface.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum OptimError {
    #[error("the search space must have at least one dimension")]
    EmptyDimension,
    #[error("{what} has length {got}, expected {expected}")]
    LengthMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("x0[{index}] = {value} is not finite")]
    NonFiniteX0 { index: usize, value: f64 },
    #[error("sigma0[{index}] = {value} must be finite and positive")]
    InvalidSigma { index: usize, value: f64 },
    #[error("bounds of coordinate {index}: lower {lower} must be {rule} upper {upper}")]
    InvalidBounds {
        index: usize,
        lower: f64,
        upper: f64,
        rule: BoundsRule,
    },
    #[error("{name} = {value} is invalid: must be {expected}")]
    InvalidSetting {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error("tell() called without a pending population from ask()")]
    NoPendingPopulation,
}

/// What an optimiser asks of each coordinate's bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoundsRule {
    /// `lower < upper`; either side may be infinite (which rules out `[inf, inf]` and NaN).
    Ordered,
    /// Both sides finite and `lower < upper`: the optimiser samples the whole box.
    Finite,
}

impl fmt::Display for BoundsRule {
    // Reads inside "lower {l} must be {rule} upper {u}".
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            BoundsRule::Ordered => "less than",
            BoundsRule::Finite => "finite and less than finite",
        })
    }
}

/// The best evaluated point of a run and its objective value. If no evaluation returned a
/// finite value, `f` is `+inf` and `x` is the (clamped) start point.
#[derive(Debug, Clone, PartialEq)]
pub struct BestPoint {
    pub x: Vec<f64>,
    pub f: f64,
}

/// A start point and its box, borrowed from an optimiser's options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxProblem<'a> {
    pub x0: &'a [f64],
    pub lower: &'a [f64],
    pub upper: &'a [f64],
}

impl<'a> BoxProblem<'a> {
    pub fn new(x0: &'a [f64], lower: &'a [f64], upper: &'a [f64]) -> Self {
        Self { x0, lower, upper }
    }

    pub fn dimension(&self) -> usize {
        self.x0.len()
    }

    /// Checks, in this order: a non-empty start, bounds of its length, a finite start, and
    /// bounds that satisfy `rule` coordinate by coordinate.
    pub fn validate(&self, rule: BoundsRule) -> Result<(), OptimError> {
        let n = self.x0.len();
        if n == 0 {
            return Err(OptimError::EmptyDimension);
        }
        for (what, v) in [("lower", self.lower), ("upper", self.upper)] {
            if v.len() != n {
                return Err(OptimError::LengthMismatch {
                    what,
                    expected: n,
                    got: v.len(),
                });
            }
        }
        if let Some((index, &value)) = self.x0.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(OptimError::NonFiniteX0 { index, value });
        }
        for (index, (&lower, &upper)) in self.lower.iter().zip(self.upper).enumerate() {
            let finite_ok = rule == BoundsRule::Ordered || (lower.is_finite() && upper.is_finite());
            if !(finite_ok && lower < upper) {
                return Err(OptimError::InvalidBounds {
                    index,
                    lower,
                    upper,
                    rule,
                });
            }
        }
        Ok(())
    }

    pub fn has_lower(&self, i: usize) -> bool {
        self.lower[i].is_finite()
    }

    pub fn has_upper(&self, i: usize) -> bool {
        self.upper[i].is_finite()
    }

    pub fn slack_lower(&self, x: &[f64], i: usize) -> f64 {
        x[i] - self.lower[i]
    }

    pub fn slack_upper(&self, x: &[f64], i: usize) -> f64 {
        self.upper[i] - x[i]
    }

    pub fn strictly_inside(&self, x: &[f64]) -> bool {
        x.iter()
            .zip(self.lower.iter().zip(self.upper))
            .all(|(v, (l, u))| l < v && v < u)
    }

    /// `x` projected onto the box coordinate by coordinate.
    pub fn project(&self, x: &[f64]) -> Vec<f64> {
        x.iter()
            .zip(self.lower.iter().zip(self.upper))
            .map(|(&v, (&l, &u))| project(v, l, u))
            .collect()
    }
}

/// Projection onto `[lower, upper]` of validated bounds (`f64::clamp` would panic on bad ones,
/// so it is avoided); a NaN `x` goes to `lower`.
pub fn project(x: f64, lower: f64, upper: f64) -> f64 {
    x.max(lower).min(upper)
}

/// The checks of single settings, each naming the setting in its error.
pub mod setting {
    use super::OptimError;

    /// `Ok` when `ok`, else an [`OptimError::InvalidSetting`] saying what was expected.
    pub fn check(
        name: &'static str,
        value: f64,
        ok: bool,
        expected: &'static str,
    ) -> Result<(), OptimError> {
        if ok {
            Ok(())
        } else {
            Err(OptimError::InvalidSetting {
                name,
                value,
                expected,
            })
        }
    }

    /// A count (budget, sample size) of at least 1.
    pub fn at_least_one(name: &'static str, value: usize) -> Result<(), OptimError> {
        check(name, value as f64, value >= 1, "at least 1")
    }

    pub fn positive(name: &'static str, value: f64) -> Result<(), OptimError> {
        check(
            name,
            value,
            value.is_finite() && value > 0.0,
            "finite and positive",
        )
    }

    pub fn non_negative(name: &'static str, value: f64) -> Result<(), OptimError> {
        check(
            name,
            value,
            value.is_finite() && value >= 0.0,
            "finite and non-negative",
        )
    }

    /// A fraction strictly between 0 and 1.
    pub fn open_unit(name: &'static str, value: f64) -> Result<(), OptimError> {
        check(name, value, value > 0.0 && value < 1.0, "in (0, 1)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_rules_differ_only_on_infinite_sides() {
        let x0 = [0.0];
        let half = BoxProblem::new(&x0, &[f64::NEG_INFINITY], &[1.0]);
        assert_eq!(half.validate(BoundsRule::Ordered), Ok(()));
        let e = half
            .validate(BoundsRule::Finite)
            .expect_err("infinite lower");
        assert_eq!(
            e.to_string(),
            "bounds of coordinate 0: lower -inf must be finite and less than finite upper 1"
        );
        let empty = BoxProblem::new(&x0, &[f64::INFINITY], &[f64::INFINITY]);
        assert!(matches!(
            empty.validate(BoundsRule::Ordered),
            Err(OptimError::InvalidBounds { index: 0, .. })
        ));
    }

    #[test]
    fn settings_name_themselves() {
        assert_eq!(
            setting::open_unit("mu_factor", 1.5).map_err(|e| e.to_string()),
            Err("mu_factor = 1.5 is invalid: must be in (0, 1)".to_string())
        );
        assert!(setting::at_least_one("budget", 1).is_ok());
        assert!(setting::positive("tol", f64::NAN).is_err());
        assert!(setting::non_negative("tol", 0.0).is_ok());
    }
}
