//! Grid geometry: which cell a world position falls in, where a cell is.
//!
//! Axes: x east, y north, metres. Columns run along +x, rows along +y; cell (0, 0) is the one with
//! the lowest x and y, and its centre is the grid origin. Cells are stored row-major:
//! `index = row * cols + col`.

use terrain_config::GridConfig;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub rows: usize,
    pub cols: usize,
    pub resolution_m: f64,
    /// World x of the centre of cell (0, 0).
    pub origin_x_m: f64,
    /// World y of the centre of cell (0, 0).
    pub origin_y_m: f64,
}

impl Grid {
    pub fn new(
        rows: usize,
        cols: usize,
        resolution_m: f64,
        origin_x_m: f64,
        origin_y_m: f64,
    ) -> Self {
        Self {
            rows,
            cols,
            resolution_m,
            origin_x_m,
            origin_y_m,
        }
    }

    pub fn from_config(c: &GridConfig) -> Self {
        Self::new(c.rows, c.cols, c.resolution_m, c.origin_x_m, c.origin_y_m)
    }

    /// Number of cells, the dimension of the map state.
    pub fn cells(&self) -> usize {
        self.rows * self.cols
    }

    pub fn index(&self, row: usize, col: usize) -> usize {
        debug_assert!(row < self.rows && col < self.cols);
        row * self.cols + col
    }

    pub fn row_col(&self, index: usize) -> (usize, usize) {
        (index / self.cols, index % self.cols)
    }

    /// World (x, y) of a cell's centre.
    pub fn cell_centre(&self, row: usize, col: usize) -> (f64, f64) {
        (
            self.origin_x_m + col as f64 * self.resolution_m,
            self.origin_y_m + row as f64 * self.resolution_m,
        )
    }

    /// The (row, col) whose centre is nearest to (x, y), not clipped to the map (may be negative or
    /// past the last cell). Ties round away from the origin cell, as MATLAB's `round` does, which
    /// is what the authors' grid conversion relied on.
    pub fn nearest_cell_unclipped(&self, x: f64, y: f64) -> (i64, i64) {
        let col = ((x - self.origin_x_m) / self.resolution_m).round() as i64;
        let row = ((y - self.origin_y_m) / self.resolution_m).round() as i64;
        (row, col)
    }

    /// The cell containing (x, y), if it is on the map.
    pub fn cell_at(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let (row, col) = self.nearest_cell_unclipped(x, y);
        (row >= 0 && col >= 0 && (row as usize) < self.rows && (col as usize) < self.cols)
            .then_some((row as usize, col as usize))
    }

    /// World extent covered by the cells: (x_min, x_max, y_min, y_max) of their outer edges.
    pub fn extent(&self) -> (f64, f64, f64, f64) {
        let h = 0.5 * self.resolution_m;
        let (x0, y0) = self.cell_centre(0, 0);
        let (x1, y1) = self.cell_centre(self.rows - 1, self.cols - 1);
        (x0 - h, x1 + h, y0 - h, y1 + h)
    }

    /// World positions of every cell centre, in index order.
    pub fn centres(&self) -> Vec<(f64, f64)> {
        (0..self.cells())
            .map(|i| {
                let (r, c) = self.row_col(i);
                self.cell_centre(r, c)
            })
            .collect()
    }
}

/// A rectangle of a grid's cells: `rows` x `cols` from (`row`, `col`); empty when either is 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CellRect {
    pub row: usize,
    pub col: usize,
    pub rows: usize,
    pub cols: usize,
}

impl From<[usize; 4]> for CellRect {
    /// From row, col, rows, cols (as the wire carries them).
    fn from([row, col, rows, cols]: [usize; 4]) -> Self {
        Self {
            row,
            col,
            rows,
            cols,
        }
    }
}

impl CellRect {
    /// Every cell of `grid`.
    pub fn whole(grid: &Grid) -> Self {
        Self {
            row: 0,
            col: 0,
            rows: grid.rows,
            cols: grid.cols,
        }
    }

    pub fn cells(&self) -> usize {
        self.rows * self.cols
    }

    /// The rectangle's cells as indices into a row-major map `cols` wide, row by row.
    pub fn indices(&self, cols: usize) -> impl Iterator<Item = usize> + '_ {
        (self.row..self.row + self.rows)
            .flat_map(move |r| (self.col..self.col + self.cols).map(move |c| r * cols + c))
    }

    /// Copies the rectangle's values (row-major, `self.cells()` of them) into a row-major map
    /// `cols` wide.
    pub fn scatter(&self, values: &[f64], map: &mut [f64], cols: usize) {
        if self.cols == 0 {
            return;
        }
        for (k, line) in values.chunks_exact(self.cols).enumerate() {
            let at = (self.row + k) * cols + self.col;
            map[at..at + self.cols].copy_from_slice(line);
        }
    }

    /// The rectangle's values of a row-major map `cols` wide, row by row.
    pub fn gather(&self, map: &[f64], cols: usize) -> Vec<f64> {
        self.indices(cols).map(|i| map[i]).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> Grid {
        Grid::new(40, 40, 0.75, -14.25, -14.25)
    }

    #[test]
    fn index_round_trips() {
        let g = Grid::new(3, 5, 1.0, 0.0, 0.0);
        for i in 0..g.cells() {
            let (r, c) = g.row_col(i);
            assert_eq!(g.index(r, c), i);
        }
        assert_eq!(g.index(2, 1), 11);
    }

    #[test]
    fn authors_convention_positions() {
        let g = paper();
        // (7.5, 7.5): column and row 30 counted from 1, i.e. 29 from 0.
        assert_eq!(g.cell_at(7.5, 7.5), Some((29, 29)));
        // The metres layout's coverage start (-10, -10): cell 7 counted from 1.
        assert_eq!(g.cell_at(-10.0, -10.0), Some((6, 6)));
        // x is a column, y is a row.
        assert_eq!(g.cell_at(7.5, -10.0), Some((6, 29)));
        assert_eq!(g.cell_at(15.0, 15.0), Some((39, 39)));
        assert_eq!(g.cell_at(-15.0, 0.0), None);
    }

    #[test]
    fn centre_maps_back_to_its_cell() {
        let g = paper();
        for r in 0..g.rows {
            for c in 0..g.cols {
                let (x, y) = g.cell_centre(r, c);
                assert_eq!(g.cell_at(x, y), Some((r, c)));
            }
        }
    }
}
