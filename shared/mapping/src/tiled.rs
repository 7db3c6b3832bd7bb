//! The large-field map: the same Kalman filter as [`crate::GaussianMap`], with the covariance kept
//! only between cells closer than a band, stored as dense blocks between square tiles.
//!
//! The map is cut into `tile x tile` cell tiles (the last row and column of tiles run past the
//! map's edge; those phantom cells are latent points that are never observed, so they change
//! nothing on the map). For every pair of tiles whose nearest cells are at most `band` cells
//! apart, one dense block of the covariance is kept; pairs further apart are taken as
//! uncorrelated. A capture updates only the tiles within the band of a measured tile, so its cost
//! depends on the footprint and the band, not on the field.
//!
//! Blocks no capture has touched are not stored: they are read from the prior. The paper's prior
//! (`P = K - K (K + s I)^-1 K`, a GP conditioned on a noisy pseudo-observation in every cell) is
//! stationary away from the edges, so it is computed once on a small representative map that has
//! the field's corners, edges and interior, by fusing those pseudo-observations with this same
//! banded filter; every tile of the field reads the representative tile at the same distances
//! from the edges. Memory thus grows with the area flown over, not with the field.
//!
//! docs/LARGE-FIELDS.md gives the error this costs against the dense filter and why the band's
//! default is seven length scales.

use crate::fusion::{
    FusionError, Observation, average_triangles, row_chunks, validate, validate_observation,
};
use crate::grid::{CellRect, Grid};
use crate::kernel::{Kernel, PriorError};
use crate::sensor::{Block, Measurement};
use faer::{Accum, MatMut, MatRef, Par, Side};
use std::sync::Arc;
use terrain_optim::parallel::for_each;

/// Tile geometry and which tile pairs are kept.
#[derive(Debug, Clone, PartialEq)]
struct Layout {
    /// Tile edge in cells.
    tile: usize,
    trows: usize,
    tcols: usize,
    /// Kept offsets (row, col) between tiles with (dr, dc) >= (0, 0) lexicographically: the
    /// stored half. Index 0 is (0, 0).
    half: Vec<(i64, i64)>,
    /// Every kept offset, both signs.
    full: Vec<(i64, i64)>,
    /// Largest |dr| or |dc| kept.
    reach: i64,
    /// `lookup[(dr + reach) * (2 reach + 1) + dc + reach]`: index into `half` when (dr, dc) is
    /// stored as is, `!index` when its negation is stored, `usize::MAX` when not kept.
    lookup: Vec<usize>,
}

impl Layout {
    fn new(rows: usize, cols: usize, tile: usize, band_cells: f64) -> Self {
        // Nearest cells of two tiles `d` apart along one axis are (|d| - 1) tile + 1 cells apart.
        let gap = |d: i64| {
            if d == 0 {
                0.0
            } else {
                ((d.abs() - 1) * tile as i64 + 1) as f64
            }
        };
        // The furthest tile offset whose gap is within the band, and never past the field.
        let widest = (rows.div_ceil(tile).max(cols.div_ceil(tile)) as i64 - 1).max(0);
        let reach = (0..=widest)
            .take_while(|&d| gap(d) <= band_cells)
            .last()
            .unwrap_or(0);
        let mut full = Vec::new();
        for dr in -reach..=reach {
            for dc in -reach..=reach {
                if gap(dr).hypot(gap(dc)) <= band_cells {
                    full.push((dr, dc));
                }
            }
        }
        let mut half: Vec<(i64, i64)> = full.iter().copied().filter(|&o| o >= (0, 0)).collect();
        half.sort();
        let side = 2 * reach + 1;
        let mut lookup = vec![usize::MAX; (side * side) as usize];
        let at = |(dr, dc): (i64, i64)| ((dr + reach) * side + dc + reach) as usize;
        for (h, &(dr, dc)) in half.iter().enumerate() {
            lookup[at((dr, dc))] = h;
            if (dr, dc) != (0, 0) {
                lookup[at((-dr, -dc))] = !h;
            }
        }
        Self {
            tile,
            trows: rows.div_ceil(tile),
            tcols: cols.div_ceil(tile),
            half,
            full,
            reach,
            lookup,
        }
    }

    fn tiles(&self) -> usize {
        self.trows * self.tcols
    }

    fn cells_per_tile(&self) -> usize {
        self.tile * self.tile
    }

    /// How the block from tile (r, c) to tile (r + dr, c + dc) is stored, if it is kept.
    fn find(&self, dr: i64, dc: i64) -> Option<Stored> {
        if dr.abs() > self.reach || dc.abs() > self.reach {
            return None;
        }
        let side = 2 * self.reach + 1;
        match self.lookup[((dr + self.reach) * side + dc + self.reach) as usize] {
            usize::MAX => None,
            h if h as isize >= 0 => Some(Stored::AsIs(h)),
            h => Some(Stored::Transposed(!h)),
        }
    }

    fn neighbour(&self, t: usize, (dr, dc): (i64, i64)) -> Option<usize> {
        let (r, c) = ((t / self.tcols) as i64 + dr, (t % self.tcols) as i64 + dc);
        (r >= 0 && c >= 0 && (r as usize) < self.trows && (c as usize) < self.tcols)
            .then(|| r as usize * self.tcols + c as usize)
    }
}

#[derive(Debug, Clone, Copy)]
enum Stored {
    /// Block (t, half[h]) with rows of the first tile.
    AsIs(usize),
    /// The second tile's block at half[h]: read transposed.
    Transposed(usize),
}

/// Where untouched blocks come from.
#[derive(Debug)]
enum Prior {
    /// The bare kernel: the same block for every tile at one offset (`[h]`).
    Stationary(Vec<Box<[f64]>>),
    /// The representative map's blocks, `[tile * half + h]`, and per axis the map's tile count
    /// and the representative's.
    Representative {
        blocks: Vec<Box<[f64]>>,
        half: usize,
        rep_tcols: usize,
        axes: [(usize, usize); 2],
    },
}

/// The representative tile of tile `i` of `n` along an axis, when the representative has `m`
/// tiles (`m` odd, or `m == n`): tiles within `(m - 1) / 2` of an edge keep their distance to
/// it, the rest read the middle tile.
fn representative(i: usize, n: usize, m: usize) -> usize {
    if n == m {
        return i;
    }
    let d = (m - 1) / 2;
    if i < d {
        i
    } else if n - 1 - i < d {
        m - (n - i)
    } else {
        d
    }
}

impl Prior {
    fn blocks(&self) -> &[Box<[f64]>] {
        match self {
            Prior::Stationary(b) | Prior::Representative { blocks: b, .. } => b,
        }
    }

    /// Which of [`Prior::blocks`] tile `t`'s block at `half[h]` reads.
    fn index(&self, layout: &Layout, t: usize, h: usize) -> usize {
        match self {
            Prior::Stationary(_) => h,
            Prior::Representative {
                half,
                rep_tcols,
                axes,
                ..
            } => {
                let (r, c) = (t / layout.tcols, t % layout.tcols);
                let rr = representative(r, axes[0].0, axes[0].1);
                let rc = representative(c, axes[1].0, axes[1].1);
                (rr * rep_tcols + rc) * half + h
            }
        }
    }

    fn block(&self, layout: &Layout, t: usize, h: usize) -> &[f64] {
        &self.blocks()[self.index(layout, t, h)]
    }
}

/// A tiled map's covariance as files hold it: the prior's distinct blocks and every touched
/// block once ([`TiledMap::export_blocks`], in that order), and for each kept pair of tiles which
/// of them it is. A block is tile² x tile², row-major: rows the first tile's cells, columns the
/// second's, each tile's cells row-major (cells past the map's edge included).
#[derive(Debug, Clone, PartialEq)]
pub struct BlockIndex {
    /// Tile edge in cells.
    pub tile: usize,
    /// Per kept pair: first tile's row and column, the second's offset in tiles (rows, cols),
    /// and the block's position among the exported blocks.
    pub pairs: Vec<[i64; 5]>,
    /// How many blocks are exported.
    pub blocks: usize,
}

/// Reusable buffers of one update.
#[derive(Debug, Default, Clone)]
struct Scratch {
    /// Position of each tile in the update's window (`u32::MAX`: not in it).
    slot: Vec<u32>,
    window: Vec<usize>,
    pht: Vec<f64>,
    s: Vec<f64>,
    innov: Vec<f64>,
}

/// A Gaussian map over a large field: mean of every cell, covariance within a band, in tiles.
#[derive(Debug)]
pub struct TiledMap {
    pub grid: Grid,
    pub mean: Vec<f64>,
    /// Batches and measurements fused so far.
    pub frames_fused: u64,
    pub measurements_fused: u64,
    /// The cells the last fused frame may have changed (mean and variance): every tile within
    /// the band of a measured tile, as one rectangle clipped to the map. Cells outside it kept
    /// their values bit for bit.
    pub last_changed: CellRect,
    layout: Layout,
    /// `[tile * half + h]`; `None` while the block is still the prior's.
    blocks: Vec<Option<Box<[f64]>>>,
    prior: Arc<Prior>,
    threads: usize,
    /// Downdates of a tile pair bounded below this are skipped: [`SKIP_BELOW`] x the signal
    /// variance, scaled down where the two tiles' smallest variances (their geometric mean)
    /// have fallen below `skip_reference`.
    skip_below: f64,
    /// The prior's smallest variance; 0 while the prior itself is built (no scaling).
    skip_reference: f64,
    scratch: Scratch,
}

/// Relative to the signal variance, the largest covariance change a skipped downdate could make
/// between tiles still at the prior's variance. Where captures have lowered the variances, the
/// threshold falls with them, so repeated captures keep lowering a place's variance far longer
/// (a capture's change falls like the variance squared, so a floor remains, much lower).
pub const SKIP_BELOW: f64 = 1e-6;

/// How the band and tiles are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiledSpec {
    /// Tile edge in cells.
    pub tile_cells: usize,
    /// Cells further apart than this (in cells, centre to centre) are taken as uncorrelated.
    pub band_cells: f64,
}

impl TiledMap {
    /// The map over `grid` with the paper's prior: `kernel` conditioned on a pseudo-observation
    /// of variance `noise_variance` in every cell, mean `prior_mean`.
    pub fn new(
        grid: Grid,
        kernel: &Kernel,
        noise_variance: f64,
        prior_mean: f64,
        spec: TiledSpec,
        threads: usize,
    ) -> Result<Self, PriorError> {
        let layout = Layout::new(grid.rows, grid.cols, spec.tile_cells, spec.band_cells);
        // Tiles within this many of an edge read the representative tile at the same distance;
        // the rest read its middle tile. A partner near an edge is then read as if it were a
        // little nearer that edge than it is, a difference the pseudo-observations screen off
        // (1.5e-8 against a prior fused over a whole 29 x 29-tile field).
        let edge = layout.reach as usize + 1;
        let rep_tiles = |n: usize| if n <= 2 * edge + 1 { n } else { 2 * edge + 1 };
        let (rep_trows, rep_tcols) = (rep_tiles(layout.trows), rep_tiles(layout.tcols));
        // The representative keeps the field's phantom margin at the far edges.
        let rep_len =
            |n_tiles: usize, rep: usize, cells: usize| cells - (n_tiles - rep) * layout.tile;
        let rep_grid = Grid::new(
            rep_len(layout.trows, rep_trows, grid.rows),
            rep_len(layout.tcols, rep_tcols, grid.cols),
            grid.resolution_m,
            grid.origin_x_m,
            grid.origin_y_m,
        );
        let kernel_blocks = layout
            .half
            .iter()
            .map(|&o| kernel_block(kernel, &layout, grid.resolution_m, o))
            .collect();
        let mut rep = Self::with_prior(
            rep_grid,
            prior_mean,
            Layout::new(
                rep_grid.rows,
                rep_grid.cols,
                spec.tile_cells,
                spec.band_cells,
            ),
            Arc::new(Prior::Stationary(kernel_blocks)),
            threads,
            SKIP_BELOW * kernel.signal_variance,
            0.0,
        );
        // One pseudo-observation per cell, a tile at a time; their value is the prior mean, so
        // only the covariance moves.
        for t in 0..rep.layout.tiles() {
            let (r0, c0) = (
                (t / rep.layout.tcols) * layout.tile,
                (t % rep.layout.tcols) * layout.tile,
            );
            let mut pseudo = Vec::with_capacity(layout.cells_per_tile());
            for r in r0..(r0 + layout.tile).min(rep_grid.rows) {
                for c in c0..(c0 + layout.tile).min(rep_grid.cols) {
                    pseudo.push((
                        Block {
                            row: r,
                            col: c,
                            rows: 1,
                            cols: 1,
                        },
                        noise_variance,
                    ));
                }
            }
            rep.update(&pseudo, None).map_err(|e| match e {
                FusionError::NotPositiveDefinite { index } => {
                    PriorError::NotPositiveDefinite { index }
                }
                _ => unreachable!("pseudo-observations lie on the map"),
            })?;
        }
        let rep_blocks: Vec<Box<[f64]>> = rep
            .blocks
            .into_iter()
            .enumerate()
            .map(|(k, b)| {
                b.unwrap_or_else(|| {
                    rep.prior
                        .block(
                            &rep.layout,
                            k / rep.layout.half.len(),
                            k % rep.layout.half.len(),
                        )
                        .into()
                })
            })
            .collect();
        // The prior's smallest variance, on the diagonals of the tiles' own blocks.
        let half = layout.half.len();
        let cpt = layout.cells_per_tile();
        let skip_reference = rep_blocks
            .iter()
            .step_by(half)
            .flat_map(|b| (0..cpt).map(move |l| b[l * cpt + l]))
            .fold(f64::INFINITY, f64::min);
        let prior = Prior::Representative {
            blocks: rep_blocks,
            half: layout.half.len(),
            rep_tcols,
            axes: [(layout.trows, rep_trows), (layout.tcols, rep_tcols)],
        };
        Ok(Self::with_prior(
            grid,
            prior_mean,
            layout,
            Arc::new(prior),
            threads,
            SKIP_BELOW * kernel.signal_variance,
            skip_reference,
        ))
    }

    fn with_prior(
        grid: Grid,
        prior_mean: f64,
        layout: Layout,
        prior: Arc<Prior>,
        threads: usize,
        skip_below: f64,
        skip_reference: f64,
    ) -> Self {
        Self {
            mean: vec![prior_mean; grid.cells()],
            grid,
            frames_fused: 0,
            measurements_fused: 0,
            last_changed: CellRect::default(),
            blocks: vec![None; layout.tiles() * layout.half.len()],
            layout,
            prior,
            threads,
            skip_below,
            skip_reference,
            scratch: Scratch::default(),
        }
    }

    pub fn cells(&self) -> usize {
        self.grid.cells()
    }

    /// Tile pairs kept per tile (both directions), and the tile edge.
    pub fn band_tiles(&self) -> (usize, usize) {
        (self.layout.full.len(), self.layout.tile)
    }

    fn locate(&self, row: usize, col: usize) -> (usize, usize) {
        let t = self.layout.tile;
        (
            (row / t) * self.layout.tcols + col / t,
            (row % t) * t + col % t,
        )
    }

    fn block(&self, t: usize, h: usize) -> &[f64] {
        let k = t * self.layout.half.len() + h;
        match &self.blocks[k] {
            Some(b) => b,
            None => self.prior.block(&self.layout, t, h),
        }
    }

    /// Covariance between cells (r1, c1) and (r2, c2); 0 beyond the band.
    pub fn covariance(&self, (r1, c1): (usize, usize), (r2, c2): (usize, usize)) -> f64 {
        self.assert_held();
        let (t1, l1) = self.locate(r1, c1);
        let (t2, l2) = self.locate(r2, c2);
        let cpt = self.layout.cells_per_tile();
        let tc = self.layout.tcols as i64;
        let (dr, dc) = (
            (t2 as i64 / tc) - (t1 as i64 / tc),
            (t2 as i64 % tc) - (t1 as i64 % tc),
        );
        match self.layout.find(dr, dc) {
            None => 0.0,
            Some(Stored::AsIs(h)) => self.block(t1, h)[l1 * cpt + l2],
            Some(Stored::Transposed(h)) => self.block(t2, h)[l2 * cpt + l1],
        }
    }

    /// The mean and dense covariance (zero beyond the band) of the cells in rows `r0..r0 + rows`
    /// and columns `c0..c0 + cols`, in the window's own row-major order: what a planner searching
    /// that part of the field needs.
    pub fn window(
        &self,
        (r0, c0): (usize, usize),
        (rows, cols): (usize, usize),
    ) -> (Vec<f64>, Vec<f64>) {
        self.assert_held();
        assert!(
            r0 + rows <= self.grid.rows && c0 + cols <= self.grid.cols,
            "window off the map"
        );
        let cells: Vec<(usize, usize)> = (r0..r0 + rows)
            .flat_map(|r| (c0..c0 + cols).map(move |c| (r, c)))
            .collect();
        let mean = cells
            .iter()
            .map(|&(r, c)| self.mean[r * self.grid.cols + c])
            .collect();
        let n = cells.len();
        let mut cov = vec![0.0; n * n];
        for (i, &a) in cells.iter().enumerate() {
            cov[i * n + i] = self.covariance(a, a);
            for (j, &b) in cells.iter().enumerate().skip(i + 1) {
                let v = self.covariance(a, b);
                cov[i * n + j] = v;
                cov[j * n + i] = v;
            }
        }
        (mean, cov)
    }

    /// Variance of every cell.
    pub fn variances(&self) -> Vec<f64> {
        self.variances_in(CellRect::whole(&self.grid))
    }

    /// Variances of the cells of `rect`, row by row.
    pub fn variances_in(&self, rect: CellRect) -> Vec<f64> {
        self.assert_held();
        let cpt = self.layout.cells_per_tile();
        let mut out = Vec::with_capacity(rect.cells());
        for r in rect.row..rect.row + rect.rows {
            for c in rect.col..rect.col + rect.cols {
                let (t, l) = self.locate(r, c);
                out.push(self.block(t, 0)[l * cpt + l]);
            }
        }
        out
    }

    pub fn trace(&self) -> f64 {
        self.variances().iter().sum()
    }

    /// Bytes held by blocks a capture has touched (the prior's are shared and counted apart).
    pub fn stored_bytes(&self) -> usize {
        let per = self.layout.cells_per_tile().pow(2) * size_of::<f64>();
        self.blocks.iter().filter(|b| b.is_some()).count() * per
    }

    /// Bytes of the prior's blocks (shared by every map cloned from one prior).
    pub fn prior_bytes(&self) -> usize {
        self.prior.blocks().len() * self.layout.cells_per_tile().pow(2) * size_of::<f64>()
    }

    /// Which exported block each kept tile pair is: see [`BlockIndex`].
    pub fn export_index(&self) -> BlockIndex {
        self.assert_held();
        let l = &self.layout;
        let mut next = self.prior.blocks().len();
        let mut pairs = Vec::new();
        for t in 0..l.tiles() {
            for (h, &(dr, dc)) in l.half.iter().enumerate() {
                if l.neighbour(t, (dr, dc)).is_none() {
                    continue;
                }
                let source = match &self.blocks[t * l.half.len() + h] {
                    Some(_) => {
                        next += 1;
                        next - 1
                    }
                    None => self.prior.index(l, t, h),
                };
                let (r, c) = (t / l.tcols, t % l.tcols);
                pairs.push([r as i64, c as i64, dr, dc, source as i64]);
            }
        }
        BlockIndex {
            tile: l.tile,
            pairs,
            blocks: next,
        }
    }

    /// The exported blocks in [`BlockIndex`] order, without copying them.
    pub fn export_blocks(&self) -> impl Iterator<Item = &[f64]> {
        self.assert_held();
        let prior = self.prior.blocks().iter().map(|b| &b[..]);
        prior.chain(self.blocks.iter().flatten().map(|b| &b[..]))
    }

    /// Lets the covariance go and keeps the mean: what a map needs no more once its mission is
    /// over. After it, fusing and predicting return [`FusionError::Released`]; reading the
    /// covariance or the variances is a programming error, and panics saying so.
    pub fn release_covariance(&mut self) {
        self.blocks = Vec::new();
        self.scratch = Scratch::default();
    }

    /// The covariance is still held (see [`Self::release_covariance`]).
    pub fn holds_covariance(&self) -> bool {
        !self.blocks.is_empty()
    }

    fn assert_held(&self) {
        assert!(
            self.holds_covariance(),
            "the tiled map's covariance was released"
        );
    }

    /// Fuses one frame (a batch of measurements). On error the map is unchanged.
    pub fn fuse(&mut self, batch: &[Measurement]) -> Result<(), FusionError> {
        if !self.holds_covariance() {
            return Err(FusionError::Released);
        }
        validate(&self.grid, batch)?;
        let values: Vec<f64> = batch.iter().map(|m| m.value).collect();
        self.last_changed = self.update(batch, Some(&values))?;
        self.frames_fused += 1;
        self.measurements_fused += batch.len() as u64;
        Ok(())
    }

    /// Covariance-only update: what the map's covariance becomes after observing these blocks.
    pub fn predict_covariance<O: Observation>(&mut self, obs: &[O]) -> Result<(), FusionError> {
        if !self.holds_covariance() {
            return Err(FusionError::Released);
        }
        for (index, o) in obs.iter().enumerate() {
            validate_observation(&self.grid, index, o)?;
        }
        self.update(obs, None).map(|_| ())
    }

    /// The update; returns the rectangle of the tiles it may have changed.
    fn update<O: Observation>(
        &mut self,
        obs: &[O],
        values: Option<&[f64]>,
    ) -> Result<CellRect, FusionError> {
        let m = obs.len();
        if m == 0 {
            return Ok(CellRect::default());
        }
        let layout = self.layout.clone();
        let layout = &layout;
        let (tile, cpt) = (layout.tile, layout.cells_per_tile());
        let mut sc = std::mem::take(&mut self.scratch);

        // The window: every tile within the band of a measured tile.
        sc.slot.clear();
        sc.slot.resize(layout.tiles(), u32::MAX);
        sc.window.clear();
        for o in obs {
            let b = o.block();
            for tr in b.row / tile..=(b.row + b.rows - 1) / tile {
                for tc in b.col / tile..=(b.col + b.cols - 1) / tile {
                    let t = tr * layout.tcols + tc;
                    for &off in &layout.full {
                        if let Some(u) = layout.neighbour(t, off)
                            && sc.slot[u] == u32::MAX
                        {
                            sc.slot[u] = 0;
                            sc.window.push(u);
                        }
                    }
                }
            }
        }
        sc.window.sort_unstable();
        for (k, &u) in sc.window.iter().enumerate() {
            sc.slot[u] = k as u32;
        }
        let changed = {
            let (mut lo, mut hi) = ((usize::MAX, usize::MAX), (0, 0));
            for &t in &sc.window {
                let (tr, tc) = (t / layout.tcols, t % layout.tcols);
                lo = (lo.0.min(tr), lo.1.min(tc));
                hi = (hi.0.max(tr), hi.1.max(tc));
            }
            let (row, col) = (lo.0 * tile, lo.1 * tile);
            CellRect {
                row,
                col,
                rows: ((hi.0 + 1) * tile).min(self.grid.rows) - row,
                cols: ((hi.1 + 1) * tile).min(self.grid.cols) - col,
            }
        };
        let rows = sc.window.len() * cpt;

        // P H^T over the window, row-major (rows x m): column j sums P's columns over block j.
        sc.pht.clear();
        sc.pht.resize(rows * m, 0.0);
        for (j, o) in obs.iter().enumerate() {
            let b = o.block();
            let w = 1.0 / b.cells() as f64;
            for r in b.row..b.row + b.rows {
                for c in b.col..b.col + b.cols {
                    let (ty, ly) = self.locate(r, c);
                    for &(dr, dc) in &layout.full {
                        let Some(tx) = layout.neighbour(ty, (dr, dc)) else {
                            continue;
                        };
                        let base = sc.slot[tx] as usize * cpt;
                        match layout.find(-dr, -dc) {
                            Some(Stored::AsIs(h)) => {
                                let blk = self.block(tx, h);
                                for lx in 0..cpt {
                                    sc.pht[(base + lx) * m + j] += w * blk[lx * cpt + ly];
                                }
                            }
                            Some(Stored::Transposed(h)) => {
                                let blk = &self.block(ty, h)[ly * cpt..(ly + 1) * cpt];
                                for (lx, v) in blk.iter().enumerate() {
                                    sc.pht[(base + lx) * m + j] += w * v;
                                }
                            }
                            None => unreachable!("offsets in `full` are kept"),
                        }
                    }
                }
            }
        }

        // S = H P H^T + R (column-major m x m).
        sc.s.clear();
        sc.s.resize(m * m, 0.0);
        for (k, o) in obs.iter().enumerate() {
            let b = o.block();
            let w = 1.0 / b.cells() as f64;
            for r in b.row..b.row + b.rows {
                for c in b.col..b.col + b.cols {
                    let (ty, ly) = self.locate(r, c);
                    let row = (sc.slot[ty] as usize * cpt + ly) * m;
                    for j in 0..m {
                        sc.s[j + k * m] += w * sc.pht[row + j];
                    }
                }
            }
            sc.s[k + k * m] += o.variance();
        }
        average_triangles(&mut sc.s, m);
        let llt = match MatRef::from_column_major_slice(&sc.s, m, m).llt(Side::Lower) {
            Ok(l) => l,
            Err(faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index }) => {
                self.scratch = sc;
                return Err(FusionError::NotPositiveDefinite { index });
            }
        };
        let l = llt.L();

        // G = P H^T L^-T: the row-major P H^T is L^-1's right-hand side in column-major form.
        {
            let g = MatMut::from_column_major_slice_mut(&mut sc.pht, m, rows);
            for_each(self.threads, row_chunks(g.transpose_mut(), 256), |chunk| {
                faer::linalg::triangular_solve::solve_lower_triangular_in_place(
                    l,
                    chunk.transpose_mut(),
                    Par::Seq,
                )
            });
        }

        if let Some(values) = values {
            sc.innov.clear();
            for (o, &z) in obs.iter().zip(values) {
                let b = o.block();
                let hm: f64 =
                    b.indices(&self.grid).map(|c| self.mean[c]).sum::<f64>() / b.cells() as f64;
                sc.innov.push(z - hm);
            }
            let y = MatMut::from_column_major_slice_mut(&mut sc.innov, m, 1);
            faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, y, Par::Seq);
            for &t in &sc.window {
                let (r0, c0) = ((t / layout.tcols) * tile, (t % layout.tcols) * tile);
                let base = sc.slot[t] as usize * cpt;
                for r in r0..(r0 + tile).min(self.grid.rows) {
                    for c in c0..(c0 + tile).min(self.grid.cols) {
                        let g = &sc.pht[(base + (r - r0) * tile + (c - c0)) * m..][..m];
                        let d: f64 = g.iter().zip(&sc.innov).map(|(a, b)| a * b).sum();
                        self.mean[r * self.grid.cols + c] += d;
                    }
                }
            }
        }

        // P <- P - G G^T on every kept block between two window tiles; blocks outside the window
        // have a zero row of G and do not move.
        let half = layout.half.len();
        // |G_a G_b^T| <= |G_a| |G_b| entry by entry (Cauchy-Schwarz on rows): a pair whose
        // bound is below `skip_below` (scaled down by the two tiles' smallest variances where
        // they are below the prior's) would move by less than that, and is left alone. Near the
        // band's edge most pairs are such; the variances stay within 1e-5 of the dense filter's
        // (and within 1e-3 relatively after 400 captures of one spot, as tested).
        let norms: Vec<f64> = (0..sc.window.len())
            .map(|k| {
                sc.pht[k * cpt * m..(k + 1) * cpt * m]
                    .chunks(m)
                    .map(|row| row.iter().map(|v| v * v).sum::<f64>().sqrt())
                    .fold(0.0, f64::max)
            })
            .collect();
        let floors: Vec<f64> = sc
            .window
            .iter()
            .map(|&t| {
                let own = self.block(t, 0);
                (0..cpt)
                    .map(|l| own[l * cpt + l])
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        let mut todo = Vec::new();
        for &t in &sc.window {
            for (h, &off) in layout.half.iter().enumerate() {
                if let Some(u) = layout.neighbour(t, off)
                    && sc.slot[u] != u32::MAX
                    && {
                        let (a, b) = (sc.slot[t] as usize, sc.slot[u] as usize);
                        let scale = (floors[a] * floors[b]).sqrt() / self.skip_reference;
                        norms[a] * norms[b] >= self.skip_below * scale.min(1.0)
                    }
                {
                    todo.push((t * half + h, t, u));
                }
            }
        }
        todo.sort_unstable();
        for &(k, t, _) in &todo {
            if self.blocks[k].is_none() {
                self.blocks[k] = Some(self.prior.block(layout, t, k % half).into());
            }
        }
        // Disjoint borrows of the blocks to update, walking only those (todo is sorted).
        let mut jobs = Vec::with_capacity(todo.len());
        let mut rest: &mut [Option<Box<[f64]>>] = &mut self.blocks;
        let mut at = 0;
        for &(k, t, u) in &todo {
            let (b, tail) = std::mem::take(&mut rest)[k - at..]
                .split_first_mut()
                .expect("k lies in the blocks");
            let b = b.as_mut().expect("materialised above");
            jobs.push((b, sc.slot[t] as usize, sc.slot[u] as usize, t == u));
            rest = tail;
            at = k + 1;
        }
        let g = &sc.pht;
        for_each(self.threads, jobs, |(b, a, c, own)| {
            let dst = MatMut::from_row_major_slice_mut(b, cpt, cpt);
            let ga = MatRef::from_row_major_slice(&g[a * cpt * m..(a + 1) * cpt * m], cpt, m);
            let gc = MatRef::from_row_major_slice(&g[c * cpt * m..(c + 1) * cpt * m], cpt, m);
            faer::linalg::matmul::matmul(dst, Accum::Add, ga, gc.transpose(), -1.0, Par::Seq);
            if own {
                // A tile's own block stays exactly symmetric whatever the GEMM's summation order.
                crate::fusion::mirror_lower(b, cpt);
            }
        });
        self.scratch = sc;
        Ok(changed)
    }
}

impl Clone for TiledMap {
    fn clone(&self) -> Self {
        Self {
            grid: self.grid,
            mean: self.mean.clone(),
            frames_fused: self.frames_fused,
            measurements_fused: self.measurements_fused,
            last_changed: self.last_changed,
            layout: self.layout.clone(),
            blocks: self.blocks.clone(),
            prior: Arc::clone(&self.prior),
            threads: self.threads,
            skip_below: self.skip_below,
            skip_reference: self.skip_reference,
            scratch: Scratch::default(),
        }
    }
}

/// The kernel between the cells of a tile and those of the tile `off` tiles away (row-major,
/// rows of the first), the same for every tile.
fn kernel_block(kernel: &Kernel, layout: &Layout, res: f64, (dr, dc): (i64, i64)) -> Box<[f64]> {
    let t = layout.tile as i64;
    let cpt = layout.cells_per_tile();
    let mut b = vec![0.0; cpt * cpt];
    for a in 0..cpt as i64 {
        for c in 0..cpt as i64 {
            let (y, x) = (dr * t + c / t - a / t, dc * t + c % t - a % t);
            b[(a * cpt as i64 + c) as usize] = kernel.eval(res * (x as f64).hypot(y as f64));
        }
    }
    b.into()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::GaussianMap;
    use crate::kernel::prior_covariance;
    use crate::sensor::SensorModel;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use terrain_config::KernelKind;

    /// The paper's hyperparameters (paper-sim.toml) and sensor.
    const ELL: f64 = 2.751972500714433;
    const SF2: f64 = 1.8221188003905089;
    const SN2: f64 = 2.0137527074704766;
    /// Seven length scales in 0.75 m cells: the default band.
    const BAND: f64 = 7.0 * ELL / 0.75;

    fn kernel() -> Kernel {
        Kernel::new(KernelKind::Matern32, ELL, SF2)
    }

    fn sensor() -> SensorModel {
        SensorModel::from_config(&terrain_config::Config::paper_sim().sensor)
    }

    fn spec() -> TiledSpec {
        TiledSpec {
            tile_cells: 6,
            band_cells: BAND,
        }
    }

    fn tiled(grid: Grid, threads: usize) -> TiledMap {
        TiledMap::new(grid, &kernel(), SN2, 0.5, spec(), threads).unwrap()
    }

    fn dense(grid: Grid) -> GaussianMap {
        let cov = prior_covariance(&grid, &kernel(), SN2, None, Par::Seq).unwrap();
        GaussianMap::new(grid, 0.5, cov).with_threads(0)
    }

    /// Largest differences of mean, variance, and covariance within the band.
    fn gaps(dense: &mut GaussianMap, tiled: &TiledMap) -> (f64, f64, f64) {
        let g = dense.grid;
        let n = g.cells();
        let worst = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max)
        };
        let dm = worst(&dense.mean, &tiled.mean);
        let dv = worst(&dense.variances(), &tiled.variances());
        let cov = dense.covariance();
        let mut dc: f64 = 0.0;
        for i in 0..n {
            for j in 0..n {
                let t = tiled.covariance(g.row_col(i), g.row_col(j));
                if t != 0.0 {
                    dc = dc.max((cov[i * n + j] - t).abs());
                }
            }
        }
        (dm, dv, dc)
    }

    /// `count` captures at random places, cycling through altitudes in every band (full
    /// resolution below 10 m, 2 x 2 blocks above), of a rough random field.
    fn captures(grid: &Grid, count: usize, seed: u64) -> Vec<Vec<Measurement>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let truth: Vec<f64> = (0..grid.cells()).map(|_| rng.random::<f64>()).collect();
        let sensor = sensor();
        (0..count)
            .map(|k| {
                let alt = [1.0, 9.0, 17.0, 25.0][k % 4] + rng.random::<f64>();
                let x = rng.random::<f64>() * grid.cols as f64 * grid.resolution_m;
                let y = rng.random::<f64>() * grid.rows as f64 * grid.resolution_m;
                sensor
                    .capture_blocks(grid, x, y, alt)
                    .into_iter()
                    .map(|b| Measurement {
                        block: b,
                        value: b.indices(grid).map(|c| truth[c]).sum::<f64>() / b.cells() as f64
                            + 0.2 * (rng.random::<f64>() - 0.5),
                        variance: sensor.variance(alt),
                    })
                    .collect()
            })
            .collect()
    }

    fn agree_over_captures(side: usize, count: usize) {
        let grid = Grid::new(side, side, 0.75, 0.0, 0.0);
        let mut d = dense(grid);
        let mut t = tiled(grid, 0);
        let (dm, dv, dc) = gaps(&mut d, &t);
        assert!(dm == 0.0 && dv < 1e-4 && dc < 1e-3, "prior: {dm} {dv} {dc}");
        for batch in captures(&grid, count, side as u64) {
            d.fuse(&batch).unwrap();
            t.fuse(&batch).unwrap();
        }
        let (dm, dv, dc) = gaps(&mut d, &t);
        eprintln!("n = {}: {dm:.2e} {dv:.2e} {dc:.2e}", side * side);
        assert!(
            dm < 1e-3 && dv < 1e-4 && dc < 1e-3,
            "n = {}: {dm} {dv} {dc}",
            side * side
        );
    }

    #[test]
    fn agrees_with_the_dense_filter_on_the_paper_map() {
        agree_over_captures(40, 24);
    }

    #[test]
    fn agrees_with_the_dense_filter_at_6400_cells() {
        agree_over_captures(80, 16);
    }

    #[test]
    fn a_narrow_band_shows_its_error() {
        // The check above can fail: at two length scales the band drops correlations of 0.2.
        let grid = Grid::new(40, 40, 0.75, 0.0, 0.0);
        let mut d = dense(grid);
        let narrow = TiledSpec {
            tile_cells: 6,
            band_cells: 2.0 * ELL / 0.75,
        };
        let mut t = TiledMap::new(grid, &kernel(), SN2, 0.5, narrow, 1).unwrap();
        for batch in captures(&grid, 8, 1) {
            d.fuse(&batch).unwrap();
            t.fuse(&batch).unwrap();
        }
        let (dm, _, _) = gaps(&mut d, &t);
        assert!(dm > 1e-2, "{dm}");
    }

    #[test]
    fn a_large_field_reads_its_prior_from_the_representative_map() {
        // 29 x 29 tiles: more than the representative's 11, so interior tiles share one prior.
        // Against the pseudo-observations fused over the whole field, tile by tile.
        let grid = Grid::new(170, 171, 0.75, 0.0, 0.0);
        let shared = tiled(grid, 0);
        let layout = shared.layout.clone();
        assert!(
            matches!(&*shared.prior, Prior::Representative { blocks, .. }
                if blocks.len() < layout.tiles() * layout.half.len() / 2)
        );
        let mut whole = TiledMap::with_prior(
            grid,
            0.5,
            layout.clone(),
            Arc::new(Prior::Stationary(
                layout
                    .half
                    .iter()
                    .map(|&o| kernel_block(&kernel(), &layout, 0.75, o))
                    .collect(),
            )),
            0,
            SKIP_BELOW * SF2,
            0.0,
        );
        for t in 0..layout.tiles() {
            let (r0, c0) = ((t / layout.tcols) * 6, (t % layout.tcols) * 6);
            let pseudo: Vec<(Block, f64)> = (r0..(r0 + 6).min(grid.rows))
                .flat_map(|r| (c0..(c0 + 6).min(grid.cols)).map(move |c| (r, c)))
                .map(|(row, col)| {
                    let b = Block {
                        row,
                        col,
                        rows: 1,
                        cols: 1,
                    };
                    (b, SN2)
                })
                .collect();
            whole.predict_covariance(&pseudo).unwrap();
        }
        let mut worst: f64 = 0.0;
        for t in 0..layout.tiles() {
            for h in 0..layout.half.len() {
                if layout.neighbour(t, layout.half[h]).is_none() {
                    continue;
                }
                for (a, b) in whole.block(t, h).iter().zip(shared.block(t, h)) {
                    worst = worst.max((a - b).abs());
                }
            }
        }
        assert!(worst < 1e-7, "{worst}");
    }

    #[test]
    fn a_refused_batch_leaves_the_map_as_it_was() {
        let grid = Grid::new(30, 30, 0.75, 0.0, 0.0);
        let mut t = tiled(grid, 1);
        t.fuse(&captures(&grid, 1, 9)[0]).unwrap();
        let (mean, var) = (t.mean.clone(), t.variances());
        let good = captures(&grid, 2, 10).pop().unwrap();
        let mut bad = good.clone();
        bad[3].block.row = 29;
        bad[3].block.rows = 2;
        let e = t.fuse(&bad).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("measurement 3: block Block { row: 29, col:"),
            "{e}"
        );
        let mut bad = good.clone();
        bad[5].value = f64::NAN;
        assert_eq!(
            t.fuse(&bad).unwrap_err().to_string(),
            "measurement 5: value = NaN is not finite"
        );
        let mut bad = good;
        bad[0].variance = 0.0;
        assert_eq!(
            t.fuse(&bad).unwrap_err().to_string(),
            "measurement 0: variance = 0 must be finite and > 0"
        );
        assert_eq!((t.variances(), t.mean, t.frames_fused), (var, mean, 1));
    }

    #[test]
    fn the_map_is_the_same_on_any_thread_count() {
        let grid = Grid::new(50, 44, 0.75, 0.0, 0.0);
        let (mut one, mut two) = (tiled(grid, 1), tiled(grid, 2));
        for batch in captures(&grid, 6, 4) {
            one.fuse(&batch).unwrap();
            two.fuse(&batch).unwrap();
        }
        assert_eq!(one.mean, two.mean);
        assert_eq!(one.blocks, two.blocks);
    }

    #[test]
    fn memory_follows_the_area_flown_not_the_field() {
        // A square kilometre: the prior is the representative's, and one capture stores only
        // the blocks within the band of its footprint.
        let grid = Grid::new(1333, 1333, 0.75, 0.0, 0.0);
        let mut t = tiled(grid, 0);
        assert!(t.prior_bytes() < 128 << 20, "{}", t.prior_bytes());
        assert_eq!(t.stored_bytes(), 0);
        let batch = sensor()
            .capture_blocks(&grid, 500.0, 500.0, 9.0)
            .into_iter()
            .map(|block| Measurement {
                block,
                value: 0.9,
                variance: 0.01,
            })
            .collect::<Vec<_>>();
        assert_eq!(batch.len(), 225);
        t.fuse(&batch).unwrap();
        // At most the tiles within the band of the footprint's (at most 4 x 4) tiles.
        let l = &t.layout;
        let bound =
            (4 + 2 * l.reach as usize).pow(2) * l.half.len() * l.cells_per_tile().pow(2) * 8;
        let stored = t.stored_bytes();
        assert!(stored > 0 && stored <= bound, "{stored} > {bound}");
        // What a frame report carries: those tiles' cells, not the field's 1.8 M.
        let side = (4 + 2 * l.reach as usize) * l.tile;
        assert!(
            t.last_changed.cells() <= side * side,
            "{:?}",
            t.last_changed
        );
        // The same place again: at most a few more blocks, at the band's edge, where the lower
        // variances make smaller downdates count.
        t.fuse(&batch).unwrap();
        assert!(
            t.stored_bytes() <= stored + stored / 100,
            "{stored} -> {}",
            t.stored_bytes()
        );
        let v = t.variances();
        let centre = grid.cell_at(500.0, 500.0).unwrap();
        assert!(v[grid.index(centre.0, centre.1)] < 0.02);
        assert!(t.mean[grid.index(centre.0, centre.1)] > 0.85);
        // Far away, the prior.
        assert_eq!(t.mean[grid.index(10, 10)], 0.5);
    }

    #[test]
    fn a_frame_changes_nothing_outside_its_rectangle() {
        // A map several bands wide, so most frames leave most cells alone.
        let grid = Grid::new(90, 75, 0.75, 0.0, 0.0);
        let mut t = tiled(grid, 1);
        let (mut mean, mut var) = (t.mean.clone(), t.variances());
        let mut smaller = 0;
        for batch in captures(&grid, 12, 5) {
            t.fuse(&batch).unwrap();
            let r = t.last_changed;
            let (new_mean, new_var) = (t.mean.clone(), t.variances());
            let inside: std::collections::HashSet<usize> = r.indices(grid.cols).collect();
            for i in (0..grid.cells()).filter(|i| !inside.contains(i)) {
                assert_eq!(
                    new_mean[i].to_bits(),
                    mean[i].to_bits(),
                    "mean of cell {i}, {r:?}"
                );
                assert_eq!(
                    new_var[i].to_bits(),
                    var[i].to_bits(),
                    "variance of cell {i}"
                );
            }
            // Applying the rectangle alone rebuilds the map.
            r.scatter(&r.gather(&new_mean, grid.cols), &mut mean, grid.cols);
            r.scatter(&t.variances_in(r), &mut var, grid.cols);
            assert_eq!((&mean, &var), (&new_mean, &new_var));
            smaller += usize::from(r.cells() < grid.cells());
        }
        assert!(
            smaller >= 6,
            "{smaller} of 12 frames changed less than the map"
        );
        t.fuse(&[]).unwrap();
        assert_eq!(t.last_changed.cells(), 0);
    }

    #[test]
    fn a_released_map_keeps_its_mean_and_refuses_to_fuse() {
        let grid = Grid::new(30, 30, 0.75, 0.0, 0.0);
        let mut t = tiled(grid, 1);
        let batches = captures(&grid, 3, 8);
        t.fuse(&batches[0]).unwrap();
        let mean = t.mean.clone();
        assert!(t.holds_covariance());
        t.release_covariance();
        assert!(!t.holds_covariance());
        assert_eq!(t.stored_bytes(), 0);
        assert_eq!(t.fuse(&batches[1]), Err(FusionError::Released));
        assert_eq!(
            t.predict_covariance(&batches[1]),
            Err(FusionError::Released)
        );
        assert_eq!((t.mean, t.frames_fused), (mean, 1));
    }

    #[test]
    #[should_panic(expected = "the tiled map's covariance was released")]
    fn reading_a_released_covariance_says_so() {
        let mut t = tiled(Grid::new(12, 12, 0.75, 0.0, 0.0), 1);
        t.release_covariance();
        let _ = t.variances();
    }

    #[test]
    fn repeated_captures_keep_lowering_the_variance_as_the_dense_filter_does() {
        // A camera that keeps seeing one place: the variance there falls far below where a
        // threshold fixed to the prior's scale stopped the downdates (about 1.7e-4 here).
        let grid = Grid::new(40, 40, 0.75, 0.0, 0.0);
        let (mut t, mut d) = (tiled(grid, 1), dense(grid));
        let s = sensor();
        for k in 0..400 {
            let batch: Vec<Measurement> = s
                .capture_blocks(&grid, 15.0 + (k % 3) as f64, 15.0, 4.0)
                .into_iter()
                .map(|block| Measurement {
                    block,
                    value: 0.7,
                    variance: s.variance(4.0),
                })
                .collect();
            t.fuse(&batch).unwrap();
            d.fuse(&batch).unwrap();
        }
        let (tv, dv) = (t.variances(), d.variances());
        let centre = grid.index(20, 20);
        assert!(dv[centre] < 1e-4, "{}", dv[centre]);
        let worst = tv
            .iter()
            .zip(&dv)
            .map(|(a, b)| (a - b).abs() / b)
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "variances differ by up to {worst} relatively");
    }

    #[test]
    fn exported_blocks_hold_the_dense_filters_covariance() {
        // Rebuilt from the export alone (as numpy would), every kept covariance is the dense
        // filter's within the band's error.
        let grid = Grid::new(20, 27, 0.75, 0.0, 0.0);
        let (mut t, mut d) = (tiled(grid, 1), dense(grid));
        for batch in captures(&grid, 3, 12) {
            t.fuse(&batch).unwrap();
            d.fuse(&batch).unwrap();
        }
        let index = t.export_index();
        let blocks: Vec<&[f64]> = t.export_blocks().collect();
        assert_eq!(blocks.len(), index.blocks);
        let (tile, cpt, n) = (index.tile, index.tile * index.tile, grid.cells());
        let cov = d.covariance();
        let (mut checked, mut worst) = (0, 0.0f64);
        for &[tr, tc, dr, dc, k] in &index.pairs {
            let b = blocks[k as usize];
            for a in 0..cpt {
                for c in 0..cpt {
                    let (r1, c1) = (tr as usize * tile + a / tile, tc as usize * tile + a % tile);
                    let (r2, c2) = (
                        (tr + dr) as usize * tile + c / tile,
                        (tc + dc) as usize * tile + c % tile,
                    );
                    if r1 < grid.rows && c1 < grid.cols && r2 < grid.rows && c2 < grid.cols {
                        let dense = cov[grid.index(r1, c1) * n + grid.index(r2, c2)];
                        worst = worst.max((b[a * cpt + c] - dense).abs());
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > n * 100, "{checked}");
        assert!(worst < 1e-4, "{worst}");
    }

    #[test]
    fn a_batch_refused_at_the_factorisation_changes_nothing() {
        let grid = Grid::new(30, 30, 0.75, 0.0, 0.0);
        let mut t = tiled(grid, 1);
        t.fuse(&captures(&grid, 1, 9)[0]).unwrap();
        // Corrupt one stored variance so S cannot be factorised for a capture over that cell.
        let (tile, cell) = t.locate(15, 15);
        let cpt = t.layout.cells_per_tile();
        let k = tile * t.layout.half.len();
        let blk = t.blocks[k].get_or_insert_with(|| t.prior.block(&t.layout, tile, 0).into());
        blk[cell * cpt + cell] = -50.0;
        let before = t.clone();
        let batch = vec![Measurement {
            block: Block {
                row: 15,
                col: 15,
                rows: 1,
                cols: 1,
            },
            value: 0.7,
            variance: 0.01,
        }];
        assert_eq!(
            t.fuse(&batch).unwrap_err(),
            FusionError::NotPositiveDefinite { index: 0 }
        );
        assert_eq!(
            (&t.mean, &t.blocks, t.frames_fused),
            (&before.mean, &before.blocks, before.frames_fused)
        );
    }

    #[test]
    fn the_memory_estimate_counts_what_the_map_holds() {
        use terrain_config::footprint::tiled_map_bytes;
        let cfg = terrain_config::Config::from_toml_str(
            include_str!("../../../configs/field-1ha.toml"),
            "field-1ha.toml",
        )
        .unwrap();
        let crate::FieldMap::Tiled(mut t) = crate::field_map(&cfg, Par::Seq).unwrap() else {
            panic!("field-1ha.toml is tiled");
        };
        let block = (t.layout.cells_per_tile().pow(2) * 8) as u128;
        let none = tiled_map_bytes(&cfg, 0);
        assert_eq!((none.touched, none.prior), (0, t.prior_bytes() as u128));
        let whole = tiled_map_bytes(&cfg, 1 << 40);
        assert_eq!(whole.touched, t.export_index().pairs.len() as u128 * block);
        let grid = t.grid;
        let top = cfg.flight.altitude_max_m;
        let batches: Vec<Vec<Measurement>> = (0..4)
            .map(|k| {
                sensor()
                    .capture_blocks(&grid, -30.0 + 20.0 * k as f64, 10.0, top)
                    .into_iter()
                    .map(|block| Measurement {
                        block,
                        value: 0.5,
                        variance: 0.04,
                    })
                    .collect()
            })
            .collect();
        for b in &batches {
            t.fuse(b).unwrap();
        }
        let four = tiled_map_bytes(&cfg, 4);
        assert!(
            (t.stored_bytes() as u128) <= four.touched,
            "{} {four:?}",
            t.stored_bytes()
        );
        // Bookkeeping is small beside the blocks: P H^T of a 25 m capture over its window.
        assert!(four.bookkeeping < 64 << 20, "{four:?}");
    }
}
