//! The "lawnmower" coverage baseline (the authors' `GP_coverage.m`): legs along y about one
//! footprint apart in x, starting in the lowest corner, one polynomial through all waypoints. Two
//! layouts: [`cells_waypoints`], the IROS runs' version in cell units, and
//! [`CoveragePattern`], their later version in metres.

use crate::objective::Bounds;
use crate::trajectory::{Trajectory, TrajectoryError, TrajectoryOptions};
use terrain_mapping::{Grid, SensorModel};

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

/// The lawnmower of the authors' IROS runs (`GP_coverage.m` at flourish_ipp 5f5a181), laid out
/// in their fractional 1-based cell coordinates and mapped to the world as
/// origin + (c - 1) resolution: the first waypoint half a footprint edge (the sensor model's odd
/// edge in cells) in from the map's corner, legs along y of four equal steps of
/// (rows - edge) / 4 cells, the next leg one edge further in x for as long as it starts on the
/// map. On the paper's map at 8.66 m (edge 15 cells) that is three legs at x = -9.375, 1.875 and
/// 13.125 m with waypoints 4.6875 m apart, fifteen in all. A footprint larger than the map makes
/// the step negative, as in the authors' loop (a short leg backwards); one exactly as large makes
/// it zero, and the repeated waypoints are dropped. Waypoints are clamped into `bounds`.
pub fn cells_waypoints(
    grid: &Grid,
    sensor: &SensorModel,
    altitude_m: f64,
    bounds: &Bounds,
) -> Vec<[f64; 3]> {
    let (edge_rows, edge_cols) = sensor.footprint_edges(altitude_m, grid.resolution_m);
    let (rows, cols) = (grid.rows as f64, grid.cols as f64);
    let step_y = (rows - edge_rows as f64) / 4.0;
    let to_world = |cx: f64, cy: f64| {
        bounds.clamp([
            grid.origin_x_m + (cx - 1.0) * grid.resolution_m,
            grid.origin_y_m + (cy - 1.0) * grid.resolution_m,
            altitude_m,
        ])
    };
    let (mut cx, mut cy) = (edge_cols as f64 / 2.0, edge_rows as f64 / 2.0);
    let mut out = vec![to_world(cx, cy)];
    let mut up = true;
    while cx < cols {
        for _ in 0..4 {
            cy += if up { step_y } else { -step_y };
            out.push(to_world(cx, cy));
        }
        // The next leg's first waypoint; the authors drop the one that lands off the map.
        cx += edge_cols as f64;
        if cx < cols {
            out.push(to_world(cx, cy));
        }
        up = !up;
    }
    out.dedup();
    out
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
    fn iros_cells_pattern_on_the_paper_map() {
        let c = terrain_config::Config::paper_sim();
        let (grid, sensor) = (
            Grid::from_config(&c.grid),
            SensorModel::from_config(&c.sensor),
        );
        let w = cells_waypoints(&grid, &sensor, 8.66, &bounds());
        // Cells 7.5 + 15 k across, 7.5 + 6.25 j along, at -15 + 0.75 c metres.
        let legs = [-9.375, 1.875, 13.125];
        let along = [-9.375, -4.6875, 0.0, 4.6875, 9.375];
        let mut want = Vec::new();
        for (k, &x) in legs.iter().enumerate() {
            for j in 0..5 {
                let y = if k % 2 == 0 { along[j] } else { along[4 - j] };
                want.push([x, y, 8.66]);
            }
        }
        assert_eq!(w.len(), 15, "{w:?}");
        for (got, want) in w.iter().zip(&want) {
            assert!(
                (0..3).all(|i| (got[i] - want[i]).abs() < 1e-12),
                "{got:?} != {want:?}"
            );
        }
        // At the IROS runs' 0.78 m/s the pattern takes just over the 200 s budget.
        let t = coverage_trajectory(&w, 0.78, &TrajectoryOptions::PAPER).unwrap();
        assert!((t.duration() - 201.92).abs() < 0.01, "{}", t.duration());
        // At 26 m the 41-cell footprint is larger than the map: the authors' leg runs backwards
        // by a quarter cell per step from cell 20.5.
        let w = cells_waypoints(&grid, &sensor, 26.0, &bounds());
        assert_eq!(w.len(), 5, "{w:?}");
        for (k, p) in w.iter().enumerate() {
            let y = -14.25 + (19.5 - 0.25 * k as f64) * 0.75;
            assert!(
                (p[0] - 0.375).abs() < 1e-12 && (p[1] - y).abs() < 1e-12,
                "{w:?}"
            );
        }
    }

    #[test]
    fn cells_pattern_ties_x_to_columns_and_y_to_rows() {
        // 20 rows x 40 columns, a camera twice as wide in x as in y: edges 7 rows x 15 columns.
        let grid = Grid::new(20, 40, 0.75, -14.25, -6.75);
        let sensor = SensorModel {
            fov_y_deg: 30.0,
            ..SensorModel::from_config(&terrain_config::Config::paper_sim().sensor)
        };
        assert_eq!(sensor.footprint_edges(8.66, 0.75), (7, 15));
        let wide = Bounds {
            min: [-15.0, -7.5, 1.0],
            max: [15.0, 7.5, 26.0],
        };
        let w = cells_waypoints(&grid, &sensor, 8.66, &wide);
        assert_eq!(w.len(), 15, "{w:?}");
        // x: cells 7.5, 22.5, 37.5; y: cell 3.5 in steps of (20 - 7) / 4 = 3.25 cells.
        let x = |c: f64| -14.25 + (c - 1.0) * 0.75;
        let y = |c: f64| -6.75 + (c - 1.0) * 0.75;
        assert_eq!(w[0], [x(7.5), y(3.5), 8.66]);
        assert_eq!(w[4], [x(7.5), y(3.5 + 13.0), 8.66]);
        assert_eq!(w[5], [x(22.5), y(3.5 + 13.0), 8.66]);
        assert_eq!(w[14], [x(37.5), y(3.5 + 13.0), 8.66]);
    }

    #[test]
    fn speed_spends_the_budget() {
        let p = CoveragePattern::authors(8.66, 60.0, 60.0);
        let w = p.waypoints(&bounds());
        let opts = TrajectoryOptions::PAPER;
        let v = speed_for_budget(&w, 200.0, 5.0, &opts).unwrap();
        let t = coverage_trajectory(&w, v, &opts).unwrap();
        assert!((t.duration() - 200.0).abs() < 1e-6, "{}", t.duration());
        // About 0.80 m/s for this pattern and budget (the IROS runs flew their cells layout at 0.78).
        assert!(v > 0.5 && v < 1.1, "{v}");
    }
}
