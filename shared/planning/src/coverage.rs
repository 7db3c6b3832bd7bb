//! The "lawnmower" coverage baseline (the authors' `GP_coverage.m`): legs along y one footprint
//! apart in x, waypoints every half footprint along a leg, starting in the lowest corner with the
//! footprint inside the bounds, one polynomial through all waypoints.

use crate::objective::Bounds;
use crate::trajectory::{Trajectory, TrajectoryError, TrajectoryOptions};

#[derive(Debug, Clone, PartialEq)]
pub struct CoveragePattern {
    pub altitude_m: f64,
    /// Distance between legs (x); the authors used one footprint width.
    pub leg_spacing_m: f64,
    /// Distance between waypoints along a leg (y); the authors used half a footprint.
    pub waypoint_spacing_m: f64,
    /// Footprint width at the altitude (x, y), metres: the pattern keeps it inside the bounds.
    pub footprint_m: [f64; 2],
}

impl CoveragePattern {
    /// The authors' pattern at `altitude_m` for a camera with these full field-of-view angles.
    pub fn authors(altitude_m: f64, fov_x_deg: f64, fov_y_deg: f64) -> Self {
        let fx = 2.0 * altitude_m * (fov_x_deg.to_radians() / 2.0).tan();
        let fy = 2.0 * altitude_m * (fov_y_deg.to_radians() / 2.0).tan();
        Self {
            altitude_m,
            leg_spacing_m: fx,
            waypoint_spacing_m: fy / 2.0,
            footprint_m: [fx, fy],
        }
    }

    /// The waypoints, boustrophedon from (x_min + fx/2, y_min + fy/2).
    pub fn waypoints(&self, bounds: &Bounds) -> Vec<[f64; 3]> {
        let [fx, fy] = self.footprint_m;
        let (y_lo, y_hi) = (bounds.min[1] + fy / 2.0, bounds.max[1] - fy / 2.0);
        let x_hi = bounds.max[0] - fx / 2.0;
        let step = self.waypoint_spacing_m.max(1e-6);
        let span = (y_hi - y_lo).max(0.0);
        let q = span / step;
        // A spacing that divides the leg to within 1 % ends on the edge; otherwise the leg gets one
        // extra, shorter step so it still finishes on the edge.
        let whole = (q - q.round()).abs() < 0.01;
        let ys: Vec<f64> = if whole {
            let count = q.round() as usize;
            (0..=count)
                .map(|k| {
                    if count == 0 {
                        y_lo
                    } else {
                        y_lo + span * k as f64 / count as f64
                    }
                })
                .collect()
        } else {
            (0..=q.floor() as usize)
                .map(|k| y_lo + k as f64 * step)
                .chain(std::iter::once(y_hi))
                .collect()
        };
        let mut out = Vec::new();
        let mut x = bounds.min[0] + fx / 2.0;
        let mut up = true;
        while x <= x_hi + 0.01 * self.leg_spacing_m.max(1e-6) {
            for &y in &ys {
                let y = if up { y } else { y_lo + y_hi - y };
                out.push([
                    x.min(x_hi.max(bounds.min[0] + fx / 2.0)),
                    y,
                    self.altitude_m,
                ]);
            }
            up = !up;
            x += self.leg_spacing_m.max(1e-6);
        }
        out
    }
}

/// The coverage trajectory at a given reference speed.
pub fn coverage_trajectory(
    waypoints: &[[f64; 3]],
    speed_mps: f64,
    trajectory: &TrajectoryOptions,
) -> Result<Trajectory, TrajectoryError> {
    let opts = TrajectoryOptions {
        max_speed_mps: speed_mps,
        ..*trajectory
    };
    Trajectory::through(waypoints, &opts)
}

/// The reference speed at which the pattern takes `budget_s` (the paper tuned the speed to the
/// budget): bisection over [0.01, max] m/s, where duration falls with speed. If even the fastest
/// pattern is longer than the budget, the fastest speed.
pub fn speed_for_budget(
    waypoints: &[[f64; 3]],
    budget_s: f64,
    max_speed_mps: f64,
    trajectory: &TrajectoryOptions,
) -> Result<f64, TrajectoryError> {
    let duration = |v: f64| coverage_trajectory(waypoints, v, trajectory).map(|t| t.duration());
    let (mut lo, mut hi) = (0.01, max_speed_mps);
    if duration(hi)? >= budget_s {
        return Ok(hi);
    }
    if duration(lo)? <= budget_s {
        return Ok(lo);
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if duration(mid)? > budget_s {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds() -> Bounds {
        Bounds {
            min: [-15.0, -15.0, 1.0],
            max: [15.0, 15.0, 26.0],
        }
    }

    #[test]
    fn authors_pattern() {
        let p = CoveragePattern::authors(8.66, 60.0, 60.0);
        assert!((p.footprint_m[0] - 10.0).abs() < 1e-3);
        let w = p.waypoints(&bounds());
        assert!(
            (w[0][0] + 10.0).abs() < 1e-3 && (w[0][1] + 10.0).abs() < 1e-3,
            "{:?}",
            w[0]
        );
        // Three legs at x = -10, 0, 10, five points each.
        assert_eq!(w.len(), 15, "{w:?}");
        let legs: Vec<f64> = w.iter().map(|p| (p[0] * 1000.0).round() / 1000.0).collect();
        assert_eq!(legs.iter().filter(|&&x| (x + 10.0).abs() < 0.01).count(), 5);
        // Boustrophedon: the second leg runs down.
        assert!(w[5][1] > w[6][1]);
        assert!(w.iter().all(|p| bounds().contains(*p)));
    }

    #[test]
    fn speed_spends_the_budget() {
        let p = CoveragePattern::authors(8.66, 60.0, 60.0);
        let w = p.waypoints(&bounds());
        let opts = TrajectoryOptions::PAPER;
        let v = speed_for_budget(&w, 200.0, 5.0, &opts).unwrap();
        let t = coverage_trajectory(&w, v, &opts).unwrap();
        assert!((t.duration() - 200.0).abs() < 1e-6, "{}", t.duration());
        // The paper's figure: about 0.78 m/s for this pattern and budget.
        assert!(v > 0.5 && v < 1.1, "{v}");
    }
}
