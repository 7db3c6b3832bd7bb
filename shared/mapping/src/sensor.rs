//! The altitude-dependent camera: noise grows with height (Eq. sensor_model), the footprint grows
//! with the field of view, and above set altitudes one measurement averages a block of cells.

use crate::grid::Grid;
use terrain_config::SensorConfig;

/// A rectangle of cells: its lowest (row, col) and its extent in cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Block {
    pub row: usize,
    pub col: usize,
    pub rows: usize,
    pub cols: usize,
}

impl Block {
    pub fn cells(&self) -> usize {
        self.rows * self.cols
    }

    /// Map indices of the cells in this block, row-major.
    pub fn indices(&self, grid: &Grid) -> impl Iterator<Item = usize> + '_ {
        let cols = grid.cols;
        (self.row..self.row + self.rows)
            .flat_map(move |r| (self.col..self.col + self.cols).map(move |c| r * cols + c))
    }

    /// True when the block lies wholly on the map.
    pub fn fits(&self, grid: &Grid) -> bool {
        self.rows > 0
            && self.cols > 0
            && self
                .row
                .checked_add(self.rows)
                .is_some_and(|e| e <= grid.rows)
            && self
                .col
                .checked_add(self.cols)
                .is_some_and(|e| e <= grid.cols)
    }
}

/// One scalar measurement: the mean of a block of cells, with its noise variance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub block: Block,
    pub value: f64,
    pub variance: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SensorModel {
    pub noise_a: f64,
    pub noise_b_per_m: f64,
    pub fov_x_deg: f64,
    pub fov_y_deg: f64,
    /// (altitude above which, downsampling factor), by increasing altitude.
    pub envelopes: Vec<(f64, usize)>,
}

impl SensorModel {
    pub fn from_config(c: &SensorConfig) -> Self {
        Self {
            noise_a: c.noise_a,
            noise_b_per_m: c.noise_b_per_m,
            fov_x_deg: c.fov_x_deg,
            fov_y_deg: c.fov_y_deg,
            envelopes: c
                .envelopes
                .iter()
                .map(|e| (e.above_altitude_m, e.downsample))
                .collect(),
        }
    }

    /// Measurement noise variance at altitude h: A (1 - e^(-B h)).
    pub fn variance(&self, altitude_m: f64) -> f64 {
        self.noise_a * (1.0 - (-self.noise_b_per_m * altitude_m).exp())
    }

    /// Downsampling factor at altitude h: that of the highest envelope strictly below h, else 1.
    pub fn downsample(&self, altitude_m: f64) -> usize {
        self.envelopes
            .iter()
            .rev()
            .find(|(above, _)| altitude_m > *above)
            .map_or(1, |&(_, f)| f)
    }

    /// Footprint edge lengths in cells (rows, cols) before clipping: ceil(2 h tan(fov / 2) / res),
    /// made odd so the footprint centres on the cell under the UAV.
    pub fn footprint_edges(&self, altitude_m: f64, resolution_m: f64) -> (usize, usize) {
        let edge = |fov_deg: f64| {
            let e = (2.0 * altitude_m * (fov_deg.to_radians() / 2.0).tan() / resolution_m).ceil();
            let e = e.max(1.0) as usize;
            if e.is_multiple_of(2) { e + 1 } else { e }
        };
        (edge(self.fov_y_deg), edge(self.fov_x_deg))
    }

    /// The cells seen from (x, y, h): the footprint centred on the nearest cell, clipped to the
    /// map. None when no cell of it is on the map.
    pub fn footprint(&self, grid: &Grid, x: f64, y: f64, altitude_m: f64) -> Option<Block> {
        let (edge_rows, edge_cols) = self.footprint_edges(altitude_m, grid.resolution_m);
        let (row, col) = grid.nearest_cell_unclipped(x, y);
        let clip = |centre: i64, edge: usize, len: usize| -> Option<(usize, usize)> {
            let half = (edge / 2) as i64;
            let lo = (centre - half).max(0);
            let hi = (centre + half).min(len as i64 - 1);
            (lo <= hi).then_some((lo as usize, (hi - lo + 1) as usize))
        };
        let (r0, nr) = clip(row, edge_rows, grid.rows)?;
        let (c0, nc) = clip(col, edge_cols, grid.cols)?;
        Some(Block {
            row: r0,
            col: c0,
            rows: nr,
            cols: nc,
        })
    }

    /// The measurement blocks of one capture: the clipped footprint tiled by factor x factor
    /// blocks anchored at its lowest corner. A block cut by the footprint's far edge covers only
    /// the cells that remain, and averages exactly those.
    pub fn capture_blocks(&self, grid: &Grid, x: f64, y: f64, altitude_m: f64) -> Vec<Block> {
        let Some(fp) = self.footprint(grid, x, y, altitude_m) else {
            return Vec::new();
        };
        tile(fp, self.downsample(altitude_m))
    }
}

/// Tiles a footprint with factor x factor blocks from its lowest corner.
pub fn tile(fp: Block, factor: usize) -> Vec<Block> {
    let f = factor.max(1);
    let mut out = Vec::with_capacity(fp.rows.div_ceil(f) * fp.cols.div_ceil(f));
    for r in (fp.row..fp.row + fp.rows).step_by(f) {
        for c in (fp.col..fp.col + fp.cols).step_by(f) {
            out.push(Block {
                row: r,
                col: c,
                rows: f.min(fp.row + fp.rows - r),
                cols: f.min(fp.col + fp.cols - c),
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> (Grid, SensorModel) {
        (
            Grid::new(40, 40, 0.75, -14.25, -14.25),
            SensorModel {
                noise_a: 0.05,
                noise_b_per_m: 0.2,
                fov_x_deg: 60.0,
                fov_y_deg: 60.0,
                envelopes: vec![(10.0, 2)],
            },
        )
    }

    #[test]
    fn footprint_edges_match_the_notes() {
        let (_, s) = paper();
        for (h, e) in [(1.0, 3), (8.66, 15), (17.0, 27), (25.0, 39), (26.0, 41)] {
            assert_eq!(s.footprint_edges(h, 0.75), (e, e), "h = {h}");
        }
    }

    #[test]
    fn edge_clipped_to_map_at_26_m() {
        let (g, s) = paper();
        let fp = s.footprint(&g, 0.0, 0.0, 26.0).unwrap();
        assert_eq!((fp.row, fp.rows, fp.col, fp.cols), (0, 40, 0, 40));
    }

    #[test]
    fn variances_match_the_notes() {
        let (_, s) = paper();
        for (h, v) in [(1.0, 0.00906), (8.66, 0.041153), (26.0, 0.04972)] {
            assert!(
                (s.variance(h) - v).abs() < 5e-6,
                "h = {h}: {}",
                s.variance(h)
            );
        }
    }

    #[test]
    fn parity_footprints() {
        let (g, s) = paper();
        // (7.5, 7.5, 8.66): rows/cols 23..37 counted from 1.
        let fp = s.footprint(&g, 7.5, 7.5, 8.66).unwrap();
        assert_eq!((fp.row, fp.rows, fp.col, fp.cols), (22, 15, 22, 15));
        // The metres layout's coverage start (-10, -10): cells 1..14 counted from 1.
        let fp = s.footprint(&g, -10.0, -10.0, 8.66).unwrap();
        assert_eq!((fp.row, fp.rows, fp.col, fp.cols), (0, 14, 0, 14));
    }

    #[test]
    fn multiresolution_blocks_at_17_m() {
        let (g, s) = paper();
        assert_eq!(s.downsample(10.0), 1);
        assert_eq!(s.downsample(10.01), 2);
        let blocks = s.capture_blocks(&g, 0.0, 0.0, 17.0);
        // 27-cell footprint: 13 full 2-blocks and one 1-cell strip per axis.
        assert_eq!(blocks.len(), 14 * 14);
        let fp = s.footprint(&g, 0.0, 0.0, 17.0).unwrap();
        assert_eq!((fp.rows, fp.cols), (27, 27));
        assert_eq!(blocks.iter().map(Block::cells).sum::<usize>(), 27 * 27);
        assert_eq!(blocks.iter().filter(|b| b.cells() == 4).count(), 13 * 13);
        assert_eq!(blocks.iter().filter(|b| b.cells() == 2).count(), 26);
        assert_eq!(blocks.iter().filter(|b| b.cells() == 1).count(), 1);
        assert_eq!(blocks[0].row, fp.row);
        assert_eq!(blocks[0].col, fp.col);
        // Every cell of the footprint is in exactly one block.
        let mut seen = vec![0; g.cells()];
        for b in &blocks {
            for i in b.indices(&g) {
                seen[i] += 1;
            }
        }
        assert_eq!(seen.iter().filter(|&&k| k == 1).count(), 27 * 27);
        assert!(seen.iter().all(|&k| k <= 1));
    }

    #[test]
    fn twenty_five_metres_gives_400_measurements() {
        let (g, s) = paper();
        // Centred: 39-cell footprint clipped to 40 - 1 = 39 cells, 20 blocks per axis.
        assert_eq!(s.capture_blocks(&g, 0.0, 0.0, 25.0).len(), 400);
    }

    #[test]
    fn per_axis_field_of_view() {
        let g = Grid::new(20, 20, 0.1, -0.9, -0.9);
        let s = SensorModel {
            noise_a: 0.1,
            noise_b_per_m: 0.2,
            fov_x_deg: 19.0,
            fov_y_deg: 23.0,
            envelopes: vec![],
        };
        let (er, ec) = s.footprint_edges(2.0, 0.1);
        assert_eq!((er, ec), (9, 7));
        let fp = s.footprint(&g, 0.0, 0.0, 2.0).unwrap();
        assert_eq!((fp.rows, fp.cols), (9, 7));
    }
}
