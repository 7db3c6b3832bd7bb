//! Between the contract's plain data and the mapping library's types.

use terrain_mapping::{Block, Grid, Measurement};
use terrain_msgs::{MapShape, WireMeasurement};

/// The map's size, as the decoders check against it.
pub fn shape(grid: &Grid) -> MapShape {
    MapShape {
        rows: grid.rows,
        cols: grid.cols,
    }
}

/// A measurement the decoders accepted (or this project wrote itself).
pub fn measurement(w: &WireMeasurement) -> Measurement {
    Measurement {
        block: Block {
            row: w.row as usize,
            col: w.col as usize,
            rows: w.rows as usize,
            cols: w.cols as usize,
        },
        value: w.value,
        variance: w.variance,
    }
}

pub fn measurements(ws: &[WireMeasurement]) -> Vec<Measurement> {
    ws.iter().map(measurement).collect()
}

/// A measurement as it goes on the wire (blocks of a map, whose sizes fit u32).
pub fn wire(m: &Measurement) -> WireMeasurement {
    WireMeasurement {
        row: m.block.row as u32,
        col: m.block.col as u32,
        rows: m.block.rows as u32,
        cols: m.block.cols as u32,
        value: m.value,
        variance: m.variance,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measurements_survive_the_wire_and_the_frame_values() {
        let m = Measurement {
            block: Block {
                row: 3,
                col: 1,
                rows: 2,
                cols: 4,
            },
            value: 0.25,
            variance: 1e-3,
        };
        assert_eq!(measurement(&wire(&m)), m);
        let f = terrain_msgs::measurement_f64s(&wire(&m));
        assert_eq!(measurement(&terrain_msgs::measurement_from_f64s(&f)), m);
        let g = Grid {
            rows: 4,
            cols: 5,
            resolution_m: 1.0,
            origin_x_m: 0.0,
            origin_y_m: 0.0,
        };
        assert_eq!(shape(&g).cells(), g.cells());
        // The contract's check and the library's agree: row 3 + 2 rows leaves a 4-row map.
        assert!(!m.block.fits(&g));
        assert!(!shape(&g).holds([3, 1, 2, 4]));
        assert!(shape(&g).holds([2, 1, 2, 4]));
    }
}
