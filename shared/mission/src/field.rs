//! Planning over a field larger than one plan can search (a tiled map): a coarse global stage
//! picks where mapping pays next, and the paper's local stage (lattice, then the refiner) plans
//! on a window of the map there. The objective stays the paper's; only the map it sees is cut.

use terrain_mapping::Grid;
use terrain_planning::objective::Bounds;

/// A square of the map's cells the local stage plans on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub row: usize,
    pub col: usize,
    pub rows: usize,
    pub cols: usize,
}

impl Window {
    /// The window as a grid of its own, in the map's frame.
    pub fn grid(&self, map: &Grid) -> Grid {
        let (x, y) = map.cell_centre(self.row, self.col);
        Grid::new(self.rows, self.cols, map.resolution_m, x, y)
    }

    /// The flight bounds cut to the window's cells (their outer edges) where the window ends
    /// inside the map; where it reaches the map's edge the flight bounds stay, so a UAV flying
    /// past the outermost cells (the flight box may be larger than the map) is still inside.
    pub fn bounds(&self, map: &Grid, flight: &Bounds) -> Bounds {
        let half = map.resolution_m / 2.0;
        let (x0, y0) = map.cell_centre(self.row, self.col);
        let (last_row, last_col) = (self.row + self.rows - 1, self.col + self.cols - 1);
        let (x1, y1) = map.cell_centre(last_row, last_col);
        let low = |limit: f64, edge: f64, at_map_edge: bool| {
            if at_map_edge { limit } else { limit.max(edge) }
        };
        let high = |limit: f64, edge: f64, at_map_edge: bool| {
            if at_map_edge { limit } else { limit.min(edge) }
        };
        Bounds {
            min: [
                low(flight.min[0], x0 - half, self.col == 0),
                low(flight.min[1], y0 - half, self.row == 0),
                flight.min[2],
            ],
            max: [
                high(flight.max[0], x1 + half, last_col + 1 == map.cols),
                high(flight.max[1], y1 + half, last_row + 1 == map.rows),
                flight.max[2],
            ],
        }
    }

    pub fn contains(&self, (row, col): (usize, usize)) -> bool {
        (self.row..self.row + self.rows).contains(&row)
            && (self.col..self.col + self.cols).contains(&col)
    }
}

/// Cells between the UAV and the window's edge, at least, when the window is moved to hold it.
const MARGIN_CELLS: usize = 2;

/// The global stage: the window of `side` cells a side (or the map, if smaller) whose summed
/// variance over interesting cells (mean >= `threshold`; every cell without one), divided by the
/// time to fly there and sweep it at `speed`, is highest. Candidates step by a quarter window.
/// The window is then moved, as little as it must, to hold the UAV (`position`) two cells in from
/// its edge, so the local plan starts inside it and leans toward the chosen part.
pub fn choose_window(
    grid: &Grid,
    mean: &[f64],
    variances: &[f64],
    threshold: Option<f64>,
    position: [f64; 3],
    side: usize,
    speed_mps: f64,
) -> Window {
    let (rows, cols) = (side.min(grid.rows), side.min(grid.cols));
    // Summed-area table of the value each cell offers.
    let w = grid.cols + 1;
    let mut sat = vec![0.0; (grid.rows + 1) * w];
    for r in 0..grid.rows {
        let mut line = 0.0;
        for c in 0..grid.cols {
            let i = r * grid.cols + c;
            // A non-finite variance offers nothing rather than poisoning every later sum.
            if threshold.is_none_or(|t| mean[i] >= t) && variances[i].is_finite() {
                line += variances[i];
            }
            sat[(r + 1) * w + c + 1] = sat[r * w + c + 1] + line;
        }
    }
    let sum = |r: usize, c: usize| {
        sat[(r + rows) * w + c + cols] - sat[r * w + c + cols] - sat[(r + rows) * w + c]
            + sat[r * w + c]
    };
    let starts = |len: usize, n: usize| {
        let step = (n / 4).max(1);
        let mut v: Vec<usize> = (0..=len - n).step_by(step).collect();
        if v.last() != Some(&(len - n)) {
            v.push(len - n);
        }
        v
    };
    // Flying twice the window's side at full speed: about what a local plan takes to sweep it.
    let sweep_s = 2.0 * side as f64 * grid.resolution_m / speed_mps;
    let mut best = (f64::NEG_INFINITY, f64::INFINITY, 0, 0);
    for &r in &starts(grid.rows, rows) {
        for &c in &starts(grid.cols, cols) {
            let (x, y) = grid.cell_centre(r + rows / 2, c + cols / 2);
            let travel_s = (x - position[0]).hypot(y - position[1]) / speed_mps;
            let rate = sum(r, c) / (travel_s + sweep_s);
            // Equal rates (nothing interesting left anywhere): the nearest window.
            if rate > best.0 || (rate == best.0 && travel_s < best.1) {
                best = (rate, travel_s, r, c);
            }
        }
    }
    let (_, _, mut r0, mut c0) = best;
    let (ur, uc) = grid.nearest_cell_unclipped(position[0], position[1]);
    let hold = |start: usize, at: i64, len: usize, n: usize| {
        let m = MARGIN_CELLS.min(n / 2) as i64;
        let (at, last) = (at.clamp(0, len as i64 - 1), (len - n) as i64);
        let lo = (at + m + 1 - n as i64).clamp(0, last);
        let hi = (at - m).clamp(lo, last);
        (start as i64).clamp(lo, hi) as usize
    };
    r0 = hold(r0, ur, grid.rows, rows);
    c0 = hold(c0, uc, grid.cols, cols);
    Window {
        row: r0,
        col: c0,
        rows,
        cols,
    }
}

/// The window a replan from `position` plans on, as the config sets the global stage
/// (`planning.field_window_cells`, `planning.max_speed_mps`): what `sim` and the pipeline's
/// planner both call.
pub fn window_for(
    config: &terrain_config::Config,
    grid: &Grid,
    mean: &[f64],
    variances: &[f64],
    threshold: Option<f64>,
    position: [f64; 3],
) -> Window {
    choose_window(
        grid,
        mean,
        variances,
        threshold,
        position,
        config.planning.field_window_cells,
        config.planning.max_speed_mps,
    )
}

/// The local stage on window `w` of `grid`: the window's own grid and the planner's settings
/// within it (lattice, search box and trajectory check kept to the window's bounds).
pub fn local_stage(
    config: &terrain_config::Config,
    grid: &Grid,
    sensor: &terrain_mapping::SensorModel,
    w: &Window,
) -> (Grid, terrain_planning::planner::ReplanSettings) {
    let wgrid = w.grid(grid);
    let bounds = w.bounds(grid, &crate::settings::flight_bounds(config));
    let settings = crate::settings::replan_settings_within(config, &wgrid, sensor, bounds);
    (wgrid, settings)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field() -> Grid {
        Grid::new(133, 133, 0.75, -49.5, -49.5)
    }

    #[test]
    fn the_window_goes_where_variance_is_and_holds_the_uav() {
        let g = field();
        let n = g.cells();
        let mean = vec![0.5; n];
        // Everything mapped (variance 0.01) but a patch in the north-east corner.
        let mut var = vec![0.01; n];
        for r in 100..133 {
            for c in 100..133 {
                var[r * g.cols + c] = 1.8;
            }
        }
        let uav = [-40.0, -40.0, 10.0];
        let w = choose_window(&g, &mean, &var, Some(0.4), uav, 40, 5.0);
        assert_eq!((w.rows, w.cols), (40, 40));
        let cell = g.cell_at(uav[0], uav[1]).unwrap();
        assert!(w.contains(cell), "{w:?}");
        // Moved from the patch only as far as it must: the UAV two cells in from its south-west
        // edge, the rest of the window toward the patch.
        assert_eq!((w.row, w.col), (cell.0 - 2, cell.1 - 2));
        // With the UAV near the patch, the window covers it.
        let w = choose_window(&g, &mean, &var, Some(0.4), [35.0, 35.0, 10.0], 40, 5.0);
        assert!(w.row >= 93 && w.col >= 93, "{w:?}");
        // Cells below the threshold offer nothing: the patch is ignored when it is not
        // interesting, and the nearest window wins.
        let low: Vec<f64> = (0..n)
            .map(|i| if var[i] > 1.0 { 0.1 } else { 0.5 })
            .collect();
        let w = choose_window(&g, &low, &var, Some(0.4), [35.0, 35.0, 10.0], 40, 5.0);
        assert!(w.row < 93 || w.col < 93, "{w:?}");
        let b = w.bounds(
            &g,
            &Bounds {
                min: [-49.875, -49.875, 1.0],
                max: [49.875, 49.875, 26.0],
            },
        );
        let (x0, y0) = g.cell_centre(w.row, w.col);
        assert_eq!(b.min, [x0 - 0.375, y0 - 0.375, 1.0]);
        assert_eq!(w.grid(&g).cell_centre(0, 0), (x0, y0));
    }

    #[test]
    fn the_window_stays_on_the_map_wherever_the_uav_is() {
        let g = field();
        let n = g.cells();
        let (mean, var) = (vec![0.5; n], vec![1.0; n]);
        let flight = Bounds {
            min: [-60.0, -60.0, 1.0],
            max: [60.0, 60.0, 26.0],
        };
        // At every corner and beyond the map (the flight box is larger than the grid).
        for p in [
            [49.875, 49.875],
            [-49.875, 49.875],
            [58.0, -58.0],
            [-60.0, -60.0],
            [0.0, 49.6],
        ] {
            let w = choose_window(&g, &mean, &var, None, [p[0], p[1], 5.0], 32, 5.0);
            assert!(
                w.row + w.rows <= g.rows && w.col + w.cols <= g.cols,
                "{p:?}: {w:?}"
            );
            let b = w.bounds(&g, &flight);
            assert!(
                (b.min[0]..=b.max[0]).contains(&p[0]) && (b.min[1]..=b.max[1]).contains(&p[1]),
                "{p:?} outside {b:?} of {w:?}"
            );
        }
        // NaN variances offer nothing; with nothing interesting anywhere, the nearest window.
        let mut v = vec![0.0; n];
        v[5] = f64::NAN;
        let w = choose_window(&g, &mean, &v, None, [40.0, 40.0, 5.0], 32, 5.0);
        assert!(w.row > 90 && w.col > 90, "{w:?}");
    }

    #[test]
    fn a_map_smaller_than_the_window_is_the_window() {
        // Wherever the UAV is, the last row included.
        let g = Grid::new(20, 30, 1.0, 0.0, 0.0);
        for uav in [[3.0, 3.0, 5.0], [5.0, 19.0, 5.0], [29.0, 19.0, 5.0]] {
            let w = choose_window(&g, &[0.5; 600], &[1.0; 600], None, uav, 40, 4.0);
            assert_eq!(
                w,
                Window {
                    row: 0,
                    col: 0,
                    rows: 20,
                    cols: 30
                },
                "{uav:?}"
            );
        }
    }
}
