//! Figures for the experiments, written as 8-bit RGB PNG files with an SVG twin: heat maps of one map layer (mean,
//! variance, ground truth), metric curves against mission time, grids of panels combining both
//! (the paper's Fig. 6 style "map at start / middle / end"), and 3-D views of a flight over a map
//! ([`flight_3d_png`], the top row of Fig. 6).
//!
//! Everything is drawn with plotters into an in-memory RGB buffer (`BitMapBackend::with_buffer`)
//! and encoded with the `png` crate, so no C library and no `image` crate are involved. The same
//! drawing code then writes the SVG (same name, `.svg`), painting each map cell and colour-bar
//! step as one filled shape where the PNG paints pixels (see [`Paint`]). Text uses
//! DejaVu Sans, embedded in the binary from `assets/DejaVuSans.ttf` (Bitstream Vera licence in
//! `assets/DejaVuSans-LICENSE.txt`) and registered with plotters once, as `"sans-serif"`.
//!
//! Maps are drawn north up: the cell row 0 (lowest y) is at the bottom of the plot, column 0 (lowest
//! x) at the left, and the axes show world metres taken from [`Grid::extent`]. The aspect ratio of
//! the map is preserved (one metre is as long on x as on y).
//!
//! Nothing here panics on bad input: wrong lengths, empty data, zero-size grids, invalid ranges and
//! sizes are [`FigureError`]s; NaN (or infinite) values are drawn as a neutral grey cell in maps and
//! as gaps in curves. A figure file is only written once the whole figure has been drawn, so an
//! error never leaves a half-written PNG behind.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::backend::RGBPixel;
use plotters::coord::Shift;
use plotters::coord::cartesian::Cartesian3d;
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use terrain_mapping::Grid;

mod flight3d;
mod line;
mod map;
mod render;
#[cfg(test)]
mod tests;

#[cfg(test)]
use flight3d::*;
pub use flight3d::{Flight3dSpec, flight_3d_png};
use line::*;
use map::*;
use render::*;

/// The embedded font (DejaVu Sans, Bitstream Vera licence, see `assets/DejaVuSans-LICENSE.txt`).
const FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
/// The family name the font is registered under; plotters' default family.
const FONT: &str = "sans-serif";
/// Largest image accepted, in pixels (about 8k x 8k), so a typo cannot allocate gigabytes.
const MAX_PIXELS: u64 = 64 * 1024 * 1024;
/// Smallest accepted image side, in pixels.
const MIN_SIDE: u32 = 32;

/// Colour of map cells whose value is NaN or infinite.
const MISSING: RGBColor = RGBColor(190, 190, 190);
/// Colour of the hatching lines drawn over masked cells.
const HATCH_LINE: RGBColor = RGBColor(40, 40, 40);
/// Colour of the flown-path overlay (drawn over a white halo).
const PATH_COLOUR: RGBColor = RGBColor(20, 20, 20);
/// Fill colour of the capture-position markers.
const POINT_COLOUR: RGBColor = RGBColor(230, 30, 40);

/// Line colours for [`Series::colour`], picked by index (wrapping around): blue, red, green, orange,
/// purple, brown, pink, grey.
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Viridis sampled at nine evenly spaced points.
const VIRIDIS: [(u8, u8, u8); 9] = [
    (0x44, 0x01, 0x54),
    (0x47, 0x2d, 0x7b),
    (0x3b, 0x52, 0x8b),
    (0x2c, 0x72, 0x8e),
    (0x21, 0x90, 0x8c),
    (0x27, 0xad, 0x81),
    (0x5d, 0xc8, 0x63),
    (0xaa, 0xdc, 0x32),
    (0xfd, 0xe7, 0x25),
];

/// A sequential white-to-dark-green ramp (as ColorBrewer's "Greens").
const GREENS: [(u8, u8, u8); 9] = [
    (0xf7, 0xfc, 0xf5),
    (0xe5, 0xf5, 0xe0),
    (0xc7, 0xe9, 0xc0),
    (0xa1, 0xd9, 0x9b),
    (0x74, 0xc4, 0x76),
    (0x41, 0xab, 0x5d),
    (0x23, 0x8b, 0x45),
    (0x00, 0x6d, 0x2c),
    (0x00, 0x44, 0x1b),
];

/// Bare soil to dense vegetation: dark brown, tan, straw, yellow-green, green, dark green.
const BROWN_GREEN: [(u8, u8, u8); 7] = [
    (102, 66, 30),
    (150, 106, 54),
    (196, 160, 98),
    (214, 204, 128),
    (160, 196, 92),
    (76, 156, 60),
    (20, 104, 40),
];

/// Why a figure could not be produced.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    /// Writing the PNG file failed.
    #[error("cannot write figure {}: {source}", path.display())]
    Io {
        /// The file that was being written.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The PNG encoder rejected the image.
    #[error("cannot encode PNG {}: {message}", path.display())]
    Encode {
        /// The file that was being written.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// A slice does not have the length the figure needs (e.g. map values vs grid cells).
    #[error("{what}: expected {expected} values, got {actual}")]
    LengthMismatch {
        /// Which input had the wrong length.
        what: &'static str,
        /// The length required.
        expected: usize,
        /// The length given.
        actual: usize,
    },
    /// There is nothing to draw (no series, no finite points, no panels).
    #[error("nothing to plot: {0}")]
    EmptyData(&'static str),
    /// The grid has no cells or a non-finite / non-positive geometry.
    #[error("invalid grid: {0}")]
    InvalidGrid(&'static str),
    /// The image (or panel) size is too small or too large.
    #[error(
        "invalid figure size {width}x{height} (each side at least {MIN_SIDE} px, at most {MAX_PIXELS} px in all)"
    )]
    InvalidSize {
        /// Requested width in pixels.
        width: u32,
        /// Requested height in pixels.
        height: u32,
    },
    /// A fixed axis or colour range is not finite or not increasing (or not positive on a log axis).
    #[error("invalid value range [{lo}, {hi}]")]
    InvalidRange {
        /// Lower bound given.
        lo: f64,
        /// Upper bound given.
        hi: f64,
    },
    /// The panel layout is unusable (zero columns).
    #[error("invalid panel layout: {0}")]
    InvalidLayout(&'static str),
    /// The embedded font could not be parsed or registered.
    #[error("the embedded font could not be registered with plotters")]
    Font,
    /// The plotting backend reported an error.
    #[error("plotting backend: {0}")]
    Backend(String),
}

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for FigureError {
    /// Keeps the backend's message; the backend error type itself is generic and short-lived.
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        FigureError::Backend(e.to_string())
    }
}

/// How map values are turned into colours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Colormap {
    /// Perceptually uniform dark-purple to yellow; the choice for variance maps.
    #[default]
    Viridis,
    /// White (low) to dark green (high).
    Greens,
    /// Brown (bare, low) to green (vegetated, high): biomass in 0..1 like the paper's Fig. 6.
    BrownGreen,
}

impl Colormap {
    /// The colour for `t` in 0..1 (clamped; NaN maps to the low end).
    pub fn colour(self, t: f64) -> RGBColor {
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        match self {
            Colormap::Viridis => ramp(&VIRIDIS, t),
            Colormap::Greens => ramp(&GREENS, t),
            Colormap::BrownGreen => ramp(&BROWN_GREEN, t),
        }
    }
}

/// Piecewise-linear interpolation between evenly spaced colour stops, `t` in 0..1.
fn ramp(stops: &[(u8, u8, u8)], t: f64) -> RGBColor {
    let n = stops.len().saturating_sub(1);
    if n == 0 {
        let (r, g, b) = stops.first().copied().unwrap_or((0, 0, 0));
        return RGBColor(r, g, b);
    }
    let x = t * n as f64;
    let i = (x.floor().max(0.0) as usize).min(n - 1);
    let f = x - i as f64;
    let (a, b) = (stops[i], stops[i + 1]);
    let mix = |p: u8, q: u8| (f64::from(p) + (f64::from(q) - f64::from(p)) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// `a` moved a fraction `f` (0..1) of the way towards `b`.
fn blend(a: RGBColor, b: RGBColor, f: f64) -> RGBColor {
    let mix = |p: u8, q: u8| (f64::from(p) * (1.0 - f) + f64::from(q) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// The line colour used for colour index `index` of [`Series::colour`].
pub fn series_colour(index: usize) -> RGBColor {
    PALETTE[index % PALETTE.len()]
}

/// Hatching of "uninteresting" cells, as the paper hatches cells whose mean is below `mu_th`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Hatch {
    /// Cells whose (mask) value is strictly below this are hatched.
    pub threshold: f64,
    /// Per-cell values the threshold applies to, in grid index order; `None` uses the plotted
    /// values themselves. Give the mean map here to hatch a variance map by its mean. NaN values
    /// are never hatched.
    pub values: Option<Vec<f64>>,
}

/// Everything about one map figure except the grid and its values.
#[derive(Debug, Clone, PartialEq)]
pub struct MapSpec {
    /// Title above the map; empty for none.
    pub title: String,
    /// Label of the colour bar (e.g. "variance"); empty for none.
    pub colorbar_label: String,
    /// Label of the x (east) axis.
    pub x_label: String,
    /// Label of the y (north) axis.
    pub y_label: String,
    /// Value-to-colour mapping.
    pub colormap: Colormap,
    /// Fixed colour range (lo, hi); `None` uses the min..max of the finite values. Values outside
    /// are clamped to the end colours.
    pub range: Option<(f64, f64)>,
    /// Image size in pixels for [`map_png`] (ignored inside [`panels_png`]).
    pub size: (u32, u32),
    /// Positions (x, y) in metres marked with small dots, e.g. where images were captured. Points
    /// off the map are not drawn.
    pub points: Vec<(f64, f64)>,
    /// A polyline (x, y) in metres, e.g. the flown path; clipped to the map.
    pub path: Vec<(f64, f64)>,
    /// Optional hatching of cells below a threshold.
    pub hatch: Option<Hatch>,
}

impl Default for MapSpec {
    /// Empty title and labels, metre axes, viridis, data range, 800x700, no overlays.
    fn default() -> Self {
        Self {
            title: String::new(),
            colorbar_label: String::new(),
            x_label: "x [m]".to_owned(),
            y_label: "y [m]".to_owned(),
            colormap: Colormap::Viridis,
            range: None,
            size: (800, 700),
            points: Vec::new(),
            path: Vec::new(),
            hatch: None,
        }
    }
}

/// Where the legend of a line plot goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Legend {
    /// Inside the plot, top right.
    #[default]
    UpperRight,
    /// Inside the plot, top left.
    UpperLeft,
    /// Inside the plot, bottom right.
    LowerRight,
    /// Inside the plot, bottom left.
    LowerLeft,
    /// No legend.
    Hidden,
}

/// Axes, title and size of a line plot.
#[derive(Debug, Clone, PartialEq)]
pub struct LinePlotSpec {
    /// Title above the plot; empty for none.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// Logarithmic y axis (the paper plots Tr(P) this way). Non-positive values are then gaps.
    pub log_y: bool,
    /// Fixed x range; `None` fits the data. Curves are clipped to it.
    pub x_range: Option<(f64, f64)>,
    /// Fixed y range; `None` fits the data (whole decades on a log axis). Curves are clipped to it.
    pub y_range: Option<(f64, f64)>,
    /// Legend placement.
    pub legend: Legend,
    /// Image size in pixels for [`line_plot_png`] (ignored inside [`panels_png`]).
    pub size: (u32, u32),
    /// Positions (x, y) marked with dots over the curves, e.g. when images were captured; they
    /// count towards fitted axis ranges. Non-finite points and points outside the axes are not
    /// drawn.
    pub points: Vec<(f64, f64)>,
    /// Legend text for [`LinePlotSpec::points`]; empty keeps them out of the legend.
    pub points_label: String,
}

impl Default for LinePlotSpec {
    /// Empty title, "time [s]" x axis, linear y fitted to the data, legend top right, 900x500,
    /// no marked points.
    fn default() -> Self {
        Self {
            title: String::new(),
            x_label: "time [s]".to_owned(),
            y_label: String::new(),
            log_y: false,
            x_range: None,
            y_range: None,
            legend: Legend::UpperRight,
            size: (900, 500),
            points: Vec::new(),
            points_label: String::new(),
        }
    }
}

/// One named curve of a line plot.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    /// Legend text; empty keeps the curve out of the legend.
    pub label: String,
    /// Colour index into the palette (see [`series_colour`]), so the same planner gets the same
    /// colour in every figure.
    pub colour: usize,
    /// The curve (x, y), drawn in the given order; non-finite points break the line.
    pub points: Vec<(f64, f64)>,
    /// Shaded band (x, lower, upper), e.g. a 95% confidence band; empty for none.
    pub band: Vec<(f64, f64, f64)>,
    /// Draw the curve dashed instead of solid.
    pub dashed: bool,
}

impl Series {
    /// A solid curve without a band.
    pub fn new(label: impl Into<String>, colour: usize, points: Vec<(f64, f64)>) -> Self {
        Self {
            label: label.into(),
            colour,
            points,
            band: Vec::new(),
            dashed: false,
        }
    }

    /// The same curve with a shaded band of (x, lower, upper).
    pub fn with_band(mut self, band: Vec<(f64, f64, f64)>) -> Self {
        self.band = band;
        self
    }

    /// The same curve, dashed.
    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }
}

/// One cell of a [`panels_png`] figure.
#[derive(Debug, Clone, Copy)]
pub enum Panel<'a> {
    /// A map, drawn as by [`map_png`] (its `spec.size` is ignored).
    Map {
        /// Geometry of the map.
        grid: &'a Grid,
        /// One value per cell, grid index order.
        values: &'a [f64],
        /// Colours, labels and overlays.
        spec: &'a MapSpec,
    },
    /// A line plot, drawn as by [`line_plot_png`] (its `spec.size` is ignored).
    Line {
        /// Axes and title.
        spec: &'a LinePlotSpec,
        /// The curves.
        series: &'a [Series],
    },
    /// An empty (white) cell.
    Blank,
}

/// How map cells and colour bars are painted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Paint {
    /// Pixel by pixel, for the PNG: every pixel takes the colour of the cell under its centre.
    Pixels,
    /// One filled shape per map cell (per block of cells beyond [`MAX_SHAPE_BLOCKS`] cells along
    /// an axis) and per colour-bar step, for the SVG: a pixel-by-pixel vector image would hold one
    /// element per pixel.
    Shapes,
}

/// Shapes along each axis a heat map is drawn with in [`Paint::Shapes`] at most: larger maps
/// are drawn in blocks of cells ([`map::CellPainter::block`]).
pub(crate) const MAX_SHAPE_BLOCKS: usize = 160;

/// Number of bands the colour bar is drawn with in [`Paint::Shapes`].
pub(crate) const BAR_STEPS: i32 = 40;

/// Pixel rectangle of a plot area in image coordinates: columns `x`, rows `y` (half-open).
#[derive(Debug, Clone, PartialEq, Eq)]
struct PlotRect {
    x: Range<i32>,
    y: Range<i32>,
}

/// Writes a heat map of one map layer to `path` as a PNG of `spec.size` pixels.
///
/// `values` holds one value per grid cell in grid index order (`row * cols + col`); the map is
/// drawn north up with world-metre axes, a colour bar labelled `spec.colorbar_label`, and the
/// overlays of `spec` (capture points, flown path, hatching). The SVG twin goes next to it.
pub fn map_png(
    path: &Path,
    grid: &Grid,
    values: &[f64],
    spec: &MapSpec,
) -> Result<(), FigureError> {
    let (rgb, _) = render_rgb(spec.size, |root| {
        draw_map(root, grid, values, spec, Paint::Pixels)
    })?;
    write_png(path, spec.size, &rgb)?;
    write_svg(path, spec.size, |root| {
        draw_map(root, grid, values, spec, Paint::Shapes).map(|_| ())
    })
}

/// Writes a line plot of `series` (metric against mission time, altitude against time, ...) to
/// `path` as a PNG of `spec.size` pixels, with optional shaded bands, a log y axis and a legend.
pub fn line_plot_png(
    path: &Path,
    spec: &LinePlotSpec,
    series: &[Series],
) -> Result<(), FigureError> {
    let (rgb, _) = render_rgb(spec.size, |root| draw_line_plot(root, spec, series))?;
    write_png(path, spec.size, &rgb)?;
    write_svg(path, spec.size, |root| draw_line_plot(root, spec, series))
}

/// Writes a grid of panels to one PNG: `cols` panels per row (fewer if there are fewer panels),
/// as many rows as needed, each panel `panel_size` pixels, filled row by row; and its SVG twin.
pub fn panels_png(
    path: &Path,
    cols: usize,
    panel_size: (u32, u32),
    panels: &[Panel<'_>],
) -> Result<(), FigureError> {
    let (size, rows, cols) = panels_layout(cols, panel_size, panels.len())?;
    let (rgb, _) = render_rgb(size, |root| {
        draw_panels(root, (rows, cols), panels, Paint::Pixels)
    })?;
    write_png(path, size, &rgb)?;
    write_svg(path, size, |root| {
        draw_panels(root, (rows, cols), panels, Paint::Shapes)
    })
}

/// Draws `panels` row by row into a `(rows, cols)` grid of `root`.
fn draw_panels<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    (rows, cols): (usize, usize),
    panels: &[Panel<'_>],
    paint: Paint,
) -> Result<(), FigureError> {
    for (area, panel) in root.split_evenly((rows, cols)).iter().zip(panels) {
        match *panel {
            Panel::Map { grid, values, spec } => {
                draw_map(area, grid, values, spec, paint)?;
            }
            Panel::Line { spec, series } => draw_line_plot(area, spec, series)?,
            Panel::Blank => {}
        }
    }
    Ok(())
}

/// Whole-image size, rows and columns of a panel grid.
fn panels_layout(
    cols: usize,
    panel_size: (u32, u32),
    count: usize,
) -> Result<((u32, u32), usize, usize), FigureError> {
    if count == 0 {
        return Err(FigureError::EmptyData("no panels"));
    }
    if cols == 0 {
        return Err(FigureError::InvalidLayout("zero columns"));
    }
    check_size(panel_size)?;
    let cols = cols.min(count);
    let rows = count.div_ceil(cols);
    let too_big = FigureError::InvalidSize {
        width: panel_size.0,
        height: panel_size.1,
    };
    let width = u32::try_from(cols)
        .ok()
        .and_then(|c| c.checked_mul(panel_size.0));
    let height = u32::try_from(rows)
        .ok()
        .and_then(|r| r.checked_mul(panel_size.1));
    match (width, height) {
        (Some(w), Some(h)) => {
            check_size((w, h)).map_err(|_| too_big)?;
            Ok(((w, h), rows, cols))
        }
        _ => Err(too_big),
    }
}
