//! The recorder's copy of a tiled map's mean and variances, kept from frame reports. Each
//! carries only the rectangle its frame changed, so they are applied strictly in fusion's order
//! (`FrameHeader::frames_fused`), starting from the prior built here. A report that comes before
//! the one it follows is dropped: it is in fusion's journal, and fusion replays it after the
//! announcement that made the gap (a restarted recorder's, or the recorder's answer to a
//! restarted fusion), in order.

use terrain_mapping::CellRect;
use terrain_msgs::{FrameHeader, FrameParts};

/// What became of a report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Taken {
    /// Applied: the copy is the map after the report's frame.
    Applied,
    /// Applied before (a replay).
    Stale,
    /// An earlier report is missing: dropped, to come again in order.
    Early,
}

pub struct MapCopy {
    pub mean: Vec<f64>,
    pub variances: Vec<f64>,
    cols: usize,
    /// Reports applied: the copy is the map after this many fused frames.
    pub applied: u64,
    /// Frame number of the last report applied.
    last_frame: Option<u64>,
}

impl MapCopy {
    /// The prior's mean and variances on a map `cols` wide.
    pub fn new(mean: Vec<f64>, variances: Vec<f64>, cols: usize) -> Self {
        Self {
            mean,
            variances,
            cols,
            applied: 0,
            last_frame: None,
        }
    }

    /// The first frame whose report the copy lacks (every frame up to the last applied one is
    /// either in it or was never fused).
    pub fn next_frame(&self) -> u64 {
        self.last_frame.map_or(0, |f| f + 1)
    }

    /// Takes a checked report: applied when it is the next fused frame.
    pub fn take(&mut self, h: &FrameHeader, parts: &FrameParts) -> Taken {
        if h.frames_fused <= self.applied {
            return Taken::Stale;
        }
        if h.frames_fused > self.applied + 1 {
            return Taken::Early;
        }
        let rect = CellRect::from(parts.rect);
        rect.scatter(parts.mean, &mut self.mean, self.cols);
        rect.scatter(parts.variances, &mut self.variances, self.cols);
        self.applied = h.frames_fused;
        self.last_frame = Some(h.frame);
        Taken::Applied
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(frame: u64, frames_fused: u64, rect: [usize; 4]) -> FrameHeader {
        FrameHeader {
            frame,
            frames_fused,
            row: rect[0] as u64,
            col: rect[1] as u64,
            rows: rect[2] as u64,
            cols: rect[3] as u64,
            ..FrameHeader::default()
        }
    }

    fn parts(rect: [usize; 4], value: f64) -> FrameParts<'static> {
        let v: &'static [f64] = Vec::leak(vec![value; rect[2] * rect[3]]);
        FrameParts {
            rect,
            mean: v,
            variances: v,
            measurements: Vec::new(),
        }
    }

    #[test]
    fn rectangles_apply_in_fused_order_only() {
        // A 4 x 5 map; frame 2 was refused, so frames 0, 1, 3 are fused frames 1, 2, 3.
        let mut m = MapCopy::new(vec![0.0; 20], vec![9.0; 20], 5);
        let (a, b, c) = ([0, 0, 2, 2], [1, 1, 2, 3], [3, 4, 1, 1]);
        let (pa, pb, pc) = (parts(a, 1.0), parts(b, 2.0), parts(c, 3.0));
        // Before the ones they follow: dropped, the copy unchanged.
        assert_eq!(m.take(&report(3, 3, c), &pc), Taken::Early);
        assert_eq!(m.take(&report(1, 2, b), &pb), Taken::Early);
        assert_eq!((m.mean[19], m.next_frame()), (0.0, 0));
        // Then, replayed in order, all of them.
        assert_eq!(m.take(&report(0, 1, a), &pa), Taken::Applied);
        assert_eq!(m.take(&report(1, 2, b), &pb), Taken::Applied);
        assert_eq!(m.take(&report(3, 3, c), &pc), Taken::Applied);
        assert_eq!((m.applied, m.next_frame()), (3, 4));
        #[rustfmt::skip]
        let want = [
            1.0, 1.0, 0.0, 0.0, 0.0,
            1.0, 2.0, 2.0, 2.0, 0.0,
            0.0, 2.0, 2.0, 2.0, 0.0,
            0.0, 0.0, 0.0, 0.0, 3.0,
        ];
        assert_eq!(m.mean, want);
        // A replay of a frame applied is left alone, even of the whole map.
        assert_eq!(m.take(&report(1, 2, b), &pb), Taken::Stale);
        let whole = [0, 0, 4, 5];
        let pw = parts(whole, 7.0);
        assert_eq!(m.take(&report(1, 2, whole), &pw), Taken::Stale);
        assert_eq!(m.mean, want);
        // Nor does a whole map jump ahead.
        assert_eq!(m.take(&report(9, 8, whole), &pw), Taken::Early);
        assert_eq!(m.take(&report(4, 4, whole), &pw), Taken::Applied);
        assert_eq!((m.mean[0], m.variances[19], m.next_frame()), (7.0, 7.0, 5));
    }
}
