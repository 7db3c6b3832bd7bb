//! Figures for the experiments, written as 8-bit RGB PNG files: heat maps of one map layer (mean,
//! variance, ground truth), metric curves against mission time, grids of panels combining both
//! (the paper's Fig. 6 style "map at start / middle / end"), and 3-D views of a flight over a map
//! ([`flight_3d_png`], the top row of Fig. 6).
//!
//! Everything is drawn with plotters into an in-memory RGB buffer (`BitMapBackend::with_buffer`)
//! and encoded with the `png` crate, so no C library and no `image` crate are involved. Text uses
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
/// overlays of `spec` (capture points, flown path, hatching).
pub fn map_png(
    path: &Path,
    grid: &Grid,
    values: &[f64],
    spec: &MapSpec,
) -> Result<(), FigureError> {
    let (rgb, _) = render_rgb(spec.size, |root| draw_map(root, grid, values, spec))?;
    write_png(path, spec.size, &rgb)
}

/// Writes a line plot of `series` (metric against mission time, altitude against time, ...) to
/// `path` as a PNG of `spec.size` pixels, with optional shaded bands, a log y axis and a legend.
pub fn line_plot_png(
    path: &Path,
    spec: &LinePlotSpec,
    series: &[Series],
) -> Result<(), FigureError> {
    let (rgb, _) = render_rgb(spec.size, |root| draw_line_plot(root, spec, series))?;
    write_png(path, spec.size, &rgb)
}

/// Writes a grid of panels to one PNG: `cols` panels per row (fewer if there are fewer panels),
/// as many rows as needed, each panel `panel_size` pixels, filled row by row.
pub fn panels_png(
    path: &Path,
    cols: usize,
    panel_size: (u32, u32),
    panels: &[Panel<'_>],
) -> Result<(), FigureError> {
    let (size, rows, cols) = panels_layout(cols, panel_size, panels.len())?;
    let (rgb, _) = render_rgb(size, |root| {
        for (area, panel) in root.split_evenly((rows, cols)).iter().zip(panels) {
            match *panel {
                Panel::Map { grid, values, spec } => {
                    draw_map(area, grid, values, spec)?;
                }
                Panel::Line { spec, series } => draw_line_plot(area, spec, series)?,
                Panel::Blank => {}
            }
        }
        Ok(())
    })?;
    write_png(path, size, &rgb)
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

/// Registers the embedded font with plotters, once per process.
fn ensure_font() -> Result<(), FigureError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()
    });
    if ok { Ok(()) } else { Err(FigureError::Font) }
}

/// Rejects image sizes that are degenerate or absurdly large.
fn check_size((width, height): (u32, u32)) -> Result<(), FigureError> {
    if width < MIN_SIDE || height < MIN_SIDE || u64::from(width) * u64::from(height) > MAX_PIXELS {
        return Err(FigureError::InvalidSize { width, height });
    }
    Ok(())
}

/// Draws with `draw` onto a white RGB canvas of `size` and returns the raw RGB bytes (row-major,
/// 3 bytes per pixel) with whatever `draw` returned.
fn render_rgb<T>(
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<T, FigureError>,
) -> Result<(Vec<u8>, T), FigureError> {
    check_size(size)?;
    ensure_font()?;
    let bytes = usize::try_from(u64::from(size.0) * u64::from(size.1) * 3).map_err(|_| {
        FigureError::InvalidSize {
            width: size.0,
            height: size.1,
        }
    })?;
    let mut rgb = vec![255u8; bytes];
    let out = {
        let backend = BitMapBackend::<RGBPixel>::with_buffer_and_format(&mut rgb, size)
            .map_err(|e| FigureError::Backend(e.to_string()))?;
        let root = backend.into_drawing_area();
        root.fill(&WHITE)?;
        let out = draw(&root)?;
        root.present()?;
        out
    };
    Ok((rgb, out))
}

/// Encodes raw RGB bytes as an 8-bit RGB PNG and writes it to `path`.
fn write_png(path: &Path, (width, height): (u32, u32), rgb: &[u8]) -> Result<(), FigureError> {
    let encode_err = |e: png::EncodingError| FigureError::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(encode_err)?;
        writer.write_image_data(rgb).map_err(encode_err)?;
        writer.finish().map_err(encode_err)?;
    }
    std::fs::write(path, bytes).map_err(|source| FigureError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Number of cells of a usable grid, or why it is unusable.
fn check_grid(grid: &Grid) -> Result<usize, FigureError> {
    if grid.rows == 0 || grid.cols == 0 {
        return Err(FigureError::InvalidGrid("no rows or no columns"));
    }
    if !(grid.resolution_m.is_finite() && grid.resolution_m > 0.0) {
        return Err(FigureError::InvalidGrid(
            "resolution must be finite and positive",
        ));
    }
    if !(grid.origin_x_m.is_finite() && grid.origin_y_m.is_finite()) {
        return Err(FigureError::InvalidGrid("origin must be finite"));
    }
    let cells = grid
        .rows
        .checked_mul(grid.cols)
        .ok_or(FigureError::InvalidGrid("too many cells"))?;
    let (x0, x1, y0, y1) = grid.extent();
    if !(usable_span(x0, x1) && usable_span(y0, y1)) {
        return Err(FigureError::InvalidGrid(
            "extent is not finite or too small to draw",
        ));
    }
    Ok(cells)
}

/// The colour range: the fixed one if given (validated), else min..max of the finite values,
/// widened around constant data and defaulting to 0..1 when no value is finite.
fn value_range(values: &[f64], fixed: Option<(f64, f64)>) -> Result<(f64, f64), FigureError> {
    let (lo, hi) = match fixed {
        Some(range) => range,
        None => {
            let (lo, hi) = finite_min_max(values.iter().copied()).unwrap_or((0.0, 1.0));
            widen_if_flat(lo, hi)
        }
    };
    if !usable_span(lo, hi) {
        return Err(FigureError::InvalidRange { lo, hi });
    }
    Ok((lo, hi))
}

/// Whether `lo..hi` is an increasing range whose width is finite and resolvable in f64 (wider
/// than a billionth of its magnitude); plotters cannot place ticks on anything else.
fn usable_span(lo: f64, hi: f64) -> bool {
    let span = hi - lo;
    lo.is_finite() && hi.is_finite() && span.is_finite() && span > 1e-9 * lo.abs().max(hi.abs())
}

/// Min and max of the finite values, `None` if there is none.
fn finite_min_max(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// Gives a zero-width range some width so that constant data can still be drawn.
fn widen_if_flat(lo: f64, hi: f64) -> (f64, f64) {
    if hi - lo > 1e-9 * lo.abs().max(hi.abs()) {
        return (lo, hi);
    }
    let pad = if lo == 0.0 { 0.5 } else { 0.05 * lo.abs() };
    (lo - pad, hi + pad)
}

/// Font sizes in pixels for a figure drawn at `scale` times the reference size.
struct Fonts {
    title: f64,
    label: f64,
    tick: f64,
    scale: f64,
}

impl Fonts {
    /// Sizes for an area of `dim` pixels whose reference size is `reference`.
    fn for_area(dim: (u32, u32), reference: (f64, f64)) -> Self {
        let scale = (f64::from(dim.0) / reference.0)
            .min(f64::from(dim.1) / reference.1)
            .clamp(0.4, 3.0);
        // Text shrinks and grows more slowly than the figure, so small panels stay readable.
        let scale = scale.sqrt();
        Self {
            title: (22.0 * scale).max(11.0),
            label: (18.0 * scale).max(10.0),
            tick: (15.0 * scale).max(9.0),
            scale,
        }
    }

    /// `base` pixels scaled like the fonts, at least 1.
    fn px(&self, base: f64) -> i32 {
        (base * self.scale).round().max(1.0) as i32
    }
}

/// Black text of `size` pixels in the embedded font.
fn text_style(size: f64) -> TextStyle<'static> {
    (FONT, size).into_font().color(&BLACK)
}

/// Width in pixels of `text` drawn in `style` on `area` (0 if it cannot be measured).
fn text_width<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: &str,
    style: &TextStyle,
) -> i32 {
    area.estimate_text_size(text, style)
        .map(|(w, _)| i32::try_from(w).unwrap_or(i32::MAX))
        .unwrap_or(0)
}

/// Draws one map figure (title, heat map, overlays, colour bar) filling `area`; returns where the
/// heat map went, in image pixels.
fn draw_map<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    grid: &Grid,
    values: &[f64],
    spec: &MapSpec,
) -> Result<PlotRect, FigureError> {
    let cells = check_grid(grid)?;
    if values.len() != cells {
        return Err(FigureError::LengthMismatch {
            what: "map values vs grid cells",
            expected: cells,
            actual: values.len(),
        });
    }
    let mask = match &spec.hatch {
        None => None,
        Some(hatch) => {
            let source = hatch.values.as_deref().unwrap_or(values);
            if source.len() != cells {
                return Err(FigureError::LengthMismatch {
                    what: "hatch values vs grid cells",
                    expected: cells,
                    actual: source.len(),
                });
            }
            Some(
                source
                    .iter()
                    .map(|v| *v < hatch.threshold)
                    .collect::<Vec<_>>(),
            )
        }
    };
    let (lo, hi) = value_range(values, spec.range)?;
    let (x_min, x_max, y_min, y_max) = grid.extent();
    let fonts = Fonts::for_area(area.dim_in_pixel(), (800.0, 700.0));
    let tick_style = text_style(fonts.tick);
    let label_style = text_style(fonts.label);

    area.fill(&WHITE)?;
    let body = if spec.title.is_empty() {
        area.clone()
    } else {
        area.titled(&spec.title, text_style(fonts.title))?
    };
    let (body_w, body_h) = body.dim_in_pixel();
    let (body_w, body_h) = (body_w as i32, body_h as i32);

    // Colour bar column: gap, bar, tick marks, tick labels, rotated label, right margin.
    let (ticks, step) = nice_ticks(lo, hi, 6);
    let tick_labels: Vec<String> = ticks.iter().map(|&v| format_tick(v, step)).collect();
    let widest_tick = tick_labels
        .iter()
        .map(|t| text_width(&body, t, &tick_style))
        .max()
        .unwrap_or(0);
    let bar = ColourBarGeometry {
        gap: fonts.px(18.0),
        width: fonts.px(24.0),
        tick_len: fonts.px(6.0),
        text_gap: fonts.px(5.0),
    };
    let label_w = if spec.colorbar_label.is_empty() {
        0
    } else {
        (fonts.label * 1.6).round() as i32
    };
    let bar_column =
        bar.gap + bar.width + bar.tick_len + bar.text_gap + widest_tick + label_w + fonts.px(10.0);
    let bar_column = bar_column.min(body_w / 2);
    let (map_area, bar_area) = body.split_horizontally(body_w - bar_column);

    // Map plot: keep one metre equally long on both axes, push the map next to the colour bar.
    let margin = fonts.px(12.0);
    let x_axis_h = (fonts.tick * 1.2 + fonts.label * 1.4).round() as i32 + fonts.px(14.0);
    let widest_y = [y_min, y_max, 0.5 * (y_min + y_max)]
        .iter()
        .map(|&v| text_width(&body, &format!("{}0", compact(v)), &tick_style))
        .max()
        .unwrap_or(0);
    let y_axis_w = widest_y + (fonts.label * 1.4).round() as i32 + fonts.px(14.0);
    let (map_w, _) = map_area.dim_in_pixel();
    let avail_w = map_w as i32 - y_axis_w - 2 * margin;
    let avail_h = body_h - x_axis_h - 2 * margin;
    if avail_w < 8 || avail_h < 8 {
        let (width, height) = area.dim_in_pixel();
        return Err(FigureError::InvalidSize { width, height });
    }
    let (extent_w, extent_h) = (x_max - x_min, y_max - y_min);
    let px_per_m = (f64::from(avail_w) / extent_w).min(f64::from(avail_h) / extent_h);
    let plot_w = ((extent_w * px_per_m).floor() as i32).clamp(1, avail_w);
    let plot_h = ((extent_h * px_per_m).floor() as i32).clamp(1, avail_h);
    let spare_w = avail_w - plot_w;
    let spare_h = avail_h - plot_h;

    let mut chart = ChartBuilder::on(&map_area)
        .margin_left(margin + spare_w)
        .margin_right(margin)
        .margin_top(margin + spare_h / 2)
        .margin_bottom(margin + spare_h - spare_h / 2)
        .x_label_area_size(x_axis_h)
        .y_label_area_size(y_axis_w)
        .build_cartesian_2d(x_min..x_max, y_min..y_max)?;
    let axis_label = |v: &f64| compact(snap_zero(*v, extent_w.max(extent_h)));
    chart
        .configure_mesh()
        .disable_mesh()
        .x_label_formatter(&axis_label)
        .y_label_formatter(&axis_label)
        .x_desc(spec.x_label.as_str())
        .y_desc(spec.y_label.as_str())
        .label_style(tick_style.clone())
        .axis_desc_style(label_style.clone())
        .x_labels(7)
        .y_labels(7)
        .draw()?;

    // Heat map, one pixel at a time: pixel row 0 is the top of the plot, i.e. the highest y.
    let plot = chart.plotting_area().strip_coord_spec();
    let (px_range, py_range) = plot.get_pixel_range();
    let (pw, ph) = (px_range.len().max(1), py_range.len().max(1));
    let hatch_period = fonts.px(11.0).max(5) as usize;
    let hatch_width = fonts.px(1.5).max(1) as usize;
    for py in 0..ph {
        let y = y_max - (py as f64 + 0.5) / ph as f64 * extent_h;
        let row = cell_index(y - y_min, grid.resolution_m, grid.rows);
        for px in 0..pw {
            let x = x_min + (px as f64 + 0.5) / pw as f64 * extent_w;
            let col = cell_index(x - x_min, grid.resolution_m, grid.cols);
            let index = row * grid.cols + col;
            let v = values[index];
            let mut colour = if v.is_finite() {
                spec.colormap.colour((v - lo) / (hi - lo))
            } else {
                MISSING
            };
            if mask.as_ref().is_some_and(|m| m[index]) {
                colour = blend(colour, WHITE, 0.4);
                if (px + py) % hatch_period < hatch_width {
                    colour = blend(colour, HATCH_LINE, 0.6);
                }
            }
            plot.draw_pixel((px as i32, py as i32), &colour)?;
        }
    }
    plot.draw(&Rectangle::new(
        [(0, 0), (pw as i32 - 1, ph as i32 - 1)],
        BLACK.stroke_width(1),
    ))?;

    // Overlays in world coordinates, clipped to the map.
    let bounds = (x_min, x_max, y_min, y_max);
    for piece in clip_polyline(&spec.path, bounds) {
        chart.draw_series(std::iter::once(PathElement::new(
            piece.clone(),
            WHITE.stroke_width(fonts.px(5.0) as u32),
        )))?;
        chart.draw_series(std::iter::once(PathElement::new(
            piece,
            PATH_COLOUR.stroke_width(fonts.px(2.0) as u32),
        )))?;
    }
    let radius = fonts.px(4.5);
    let inside = spec.points.iter().copied().filter(|&(x, y)| {
        x.is_finite()
            && y.is_finite()
            && (x_min..=x_max).contains(&x)
            && (y_min..=y_max).contains(&y)
    });
    for p in inside {
        chart.draw_series(std::iter::once(Circle::new(
            p,
            radius,
            POINT_COLOUR.filled(),
        )))?;
        chart.draw_series(std::iter::once(Circle::new(
            p,
            radius,
            WHITE.stroke_width(1),
        )))?;
    }

    // Colour bar, aligned with the plot rows.
    let (_, bar_y0) = bar_area.get_base_pixel();
    let top = py_range.start - bar_y0;
    draw_colour_bar(
        &bar_area,
        &bar,
        (top, ph as i32),
        spec.colormap,
        (lo, hi),
        ticks.iter().copied().zip(tick_labels),
        &spec.colorbar_label,
        &fonts,
    )?;

    Ok(PlotRect {
        x: px_range,
        y: py_range,
    })
}

/// Index of the cell containing offset `d` metres from the grid edge, clamped to `0..n`.
fn cell_index(d: f64, resolution: f64, n: usize) -> usize {
    let i = (d / resolution).floor();
    if i <= 0.0 { 0 } else { (i as usize).min(n - 1) }
}

/// Horizontal layout of the colour bar column, in pixels from its left edge.
struct ColourBarGeometry {
    gap: i32,
    width: i32,
    tick_len: i32,
    text_gap: i32,
}

/// Draws the colour bar in `area`: a vertical gradient `rows` = (top, height) pixels, ticks with
/// labels on its right and the rotated `label` beyond them.
#[allow(clippy::too_many_arguments)]
fn draw_colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    bar: &ColourBarGeometry,
    (top, height): (i32, i32),
    colormap: Colormap,
    (lo, hi): (f64, f64),
    ticks: impl Iterator<Item = (f64, String)>,
    label: &str,
    fonts: &Fonts,
) -> Result<(), FigureError> {
    let x0 = bar.gap;
    let x1 = bar.gap + bar.width;
    let height = height.max(1);
    for i in 0..height {
        let t = 1.0 - (f64::from(i) + 0.5) / f64::from(height);
        let colour = colormap.colour(t);
        for x in x0..x1 {
            area.draw_pixel((x, top + i), &colour)?;
        }
    }
    area.draw(&Rectangle::new(
        [(x0 - 1, top - 1), (x1, top + height)],
        BLACK.stroke_width(1),
    ))?;
    let tick_style = text_style(fonts.tick).pos(Pos::new(HPos::Left, VPos::Center));
    let mut right = x1 + bar.tick_len + bar.text_gap;
    let mut text_right = right;
    for (v, text) in ticks {
        let y = top + ((hi - v) / (hi - lo) * f64::from(height - 1)).round() as i32;
        area.draw(&PathElement::new(
            vec![(x1, y), (x1 + bar.tick_len, y)],
            BLACK.stroke_width(1),
        ))?;
        area.draw_text(&text, &tick_style, (right, y))?;
        text_right = text_right.max(right + text_width(area, &text, &tick_style));
    }
    right = text_right;
    if !label.is_empty() {
        let style = text_style(fonts.label)
            .pos(Pos::new(HPos::Center, VPos::Center))
            .transform(FontTransform::Rotate270);
        let x = right + (fonts.label * 0.9).round() as i32;
        area.draw_text(label, &style, (x, top + height / 2))?;
    }
    Ok(())
}

/// Round-numbered ticks covering `lo..=hi`, about `target` of them, and their spacing.
fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
    let span = hi - lo;
    if !(span.is_finite() && span > 0.0) || target == 0 {
        return (vec![lo], 1.0);
    }
    let raw = span / target as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = magnitude
        * match raw / magnitude {
            f if f < 1.5 => 1.0,
            f if f < 3.0 => 2.0,
            f if f < 7.0 => 5.0,
            _ => 10.0,
        };
    let first = (lo / step).ceil();
    let ticks = (0..=4 * target)
        .map(|i| (first + i as f64) * step)
        .take_while(|&v| v <= hi + step * 1e-9)
        .map(|v| if v.abs() < step * 1e-9 { 0.0 } else { v })
        .collect();
    (ticks, step)
}

/// A tick label for `v` on an axis with tick spacing `step`: fixed decimals when they fit,
/// scientific notation for very small or very large numbers.
fn format_tick(v: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    if decimals > 4 || v.abs() >= 1e5 {
        return compact(v);
    }
    format!("{v:.decimals$}")
}

/// `v`, or 0 if it is a rounding error away from 0 on an axis `span` long (tick positions
/// computed as start + i * step land on -2.2e-16 instead of 0).
fn snap_zero(v: f64, span: f64) -> f64 {
    if v.abs() <= 1e-9 * span.abs() { 0.0 } else { v }
}

/// `v` with four significant digits, plain in 1e-3..1e5 and scientific outside.
fn compact(v: f64) -> String {
    if v == 0.0 {
        return "0".to_owned();
    }
    if !v.is_finite() {
        return format!("{v}");
    }
    let digits = v.abs().log10().floor() as i32;
    let scale = 10f64.powi(3 - digits);
    let r = (v * scale).round() / scale;
    if (1e-3..1e5).contains(&r.abs()) {
        format!("{r}")
    } else {
        format!("{r:e}")
    }
}

/// A curve ready to draw: pieces of polyline inside the axes, the band polygon (if any), style.
struct PreparedSeries {
    label: String,
    colour: RGBColor,
    dashed: bool,
    pieces: Vec<Vec<(f64, f64)>>,
    band: Vec<(f64, f64)>,
}

/// Draws one line plot filling `area`.
fn draw_line_plot<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    spec: &LinePlotSpec,
    series: &[Series],
) -> Result<(), FigureError> {
    if series.is_empty() && spec.points.is_empty() {
        return Err(FigureError::EmptyData("no series"));
    }
    let usable = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!spec.log_y || y > 0.0);
    let curve_points = || {
        series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .chain(spec.points.iter().copied())
            .filter(usable)
    };
    let band_points = || {
        series
            .iter()
            .flat_map(|s| s.band.iter().flat_map(|&(x, lo, hi)| [(x, lo), (x, hi)]))
            .filter(usable)
    };
    if curve_points().next().is_none() {
        return Err(FigureError::EmptyData(if spec.log_y {
            "no finite positive points for a log axis"
        } else {
            "no finite points"
        }));
    }

    let x_range = match spec.x_range {
        Some((lo, hi)) if usable_span(lo, hi) => (lo, hi),
        Some((lo, hi)) => return Err(FigureError::InvalidRange { lo, hi }),
        None => {
            let (lo, hi) = finite_min_max(curve_points().chain(band_points()).map(|p| p.0))
                .unwrap_or((0.0, 1.0));
            widen_if_flat(lo, hi)
        }
    };
    let y_range = match spec.y_range {
        Some((lo, hi)) if usable_span(lo, hi) && (!spec.log_y || lo > 0.0) => (lo, hi),
        Some((lo, hi)) => return Err(FigureError::InvalidRange { lo, hi }),
        None => {
            let (lo, hi) = finite_min_max(curve_points().chain(band_points()).map(|p| p.1))
                .unwrap_or((1.0, 10.0));
            if spec.log_y {
                let a = lo.log10().floor().clamp(-300.0, 299.0);
                let b = hi.log10().ceil().clamp(a + 1.0, 300.0);
                (10f64.powf(a), 10f64.powf(b))
            } else {
                let (lo, hi) = widen_if_flat(lo, hi);
                let pad = 0.05 * (hi - lo);
                (lo - pad, hi + pad)
            }
        }
    };
    // Auto ranges of extreme data can still overflow; plotters cannot tick such axes.
    for (lo, hi) in [x_range, y_range] {
        if !usable_span(lo, hi) {
            return Err(FigureError::InvalidRange { lo, hi });
        }
    }

    // Clip curves and clamp bands in axis space (log10 y on a log axis).
    let to_axis = |y: f64| if spec.log_y { y.log10() } else { y };
    let from_axis = |y: f64| if spec.log_y { 10f64.powf(y) } else { y };
    let bounds = (x_range.0, x_range.1, to_axis(y_range.0), to_axis(y_range.1));
    let prepared: Vec<PreparedSeries> = series
        .iter()
        .map(|s| {
            let axis_points: Vec<(f64, f64)> = s
                .points
                .iter()
                .map(|&p| {
                    if usable(&p) {
                        (p.0, to_axis(p.1))
                    } else {
                        (f64::NAN, f64::NAN)
                    }
                })
                .collect();
            let pieces = clip_polyline(&axis_points, bounds)
                .into_iter()
                .map(|piece| piece.into_iter().map(|(x, y)| (x, from_axis(y))).collect())
                .collect();
            let clamp_y = |y: f64| {
                let y = if spec.log_y && y <= 0.0 { y_range.0 } else { y };
                y.clamp(y_range.0, y_range.1)
            };
            let band: Vec<(f64, f64, f64)> = s
                .band
                .iter()
                .copied()
                .filter(|&(x, lo, hi)| {
                    x.is_finite()
                        && lo.is_finite()
                        && hi.is_finite()
                        && (x_range.0..=x_range.1).contains(&x)
                })
                .collect();
            let polygon = band
                .iter()
                .map(|&(x, _, hi)| (x, clamp_y(hi)))
                .chain(band.iter().rev().map(|&(x, lo, _)| (x, clamp_y(lo))))
                .collect();
            PreparedSeries {
                label: s.label.clone(),
                colour: series_colour(s.colour),
                dashed: s.dashed,
                pieces,
                band: polygon,
            }
        })
        .collect();

    let fonts = Fonts::for_area(area.dim_in_pixel(), (900.0, 500.0));
    let tick_style = text_style(fonts.tick);
    let widest_y = [y_range.0, y_range.1, 0.5 * (y_range.0 + y_range.1)]
        .iter()
        .map(|&v| {
            let text = if spec.log_y {
                format_log_tick(v)
            } else {
                compact(v)
            };
            text_width(area, &format!("{text}0"), &tick_style)
        })
        .max()
        .unwrap_or(0);
    let layout = LineLayout {
        margin: fonts.px(14.0),
        x_axis_h: (fonts.tick * 1.2 + fonts.label * 1.4).round() as i32 + fonts.px(14.0),
        y_axis_w: widest_y + (fonts.label * 1.4).round() as i32 + fonts.px(14.0),
    };

    area.fill(&WHITE)?;
    let x_range = x_range.0..x_range.1;
    if spec.log_y {
        let y: LogCoord<f64> = (y_range.0..y_range.1).log_scale().into();
        plot_curves(area, spec, &prepared, x_range, y, &layout, &fonts)
    } else {
        let y: RangedCoordf64 = (y_range.0..y_range.1).into();
        plot_curves(area, spec, &prepared, x_range, y, &layout, &fonts)
    }
}

/// Margins and label areas of a line plot, in pixels.
struct LineLayout {
    margin: i32,
    x_axis_h: i32,
    y_axis_w: i32,
}

/// Builds the chart with y coordinate `y` (linear or log) and draws axes, bands, curves, legend.
fn plot_curves<DB, Y>(
    area: &DrawingArea<DB, Shift>,
    spec: &LinePlotSpec,
    series: &[PreparedSeries],
    x: Range<f64>,
    y: Y,
    layout: &LineLayout,
    fonts: &Fonts,
) -> Result<(), FigureError>
where
    DB: DrawingBackend,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let mut builder = ChartBuilder::on(area);
    builder
        .margin(layout.margin)
        .margin_right(layout.margin + fonts.px(12.0))
        .x_label_area_size(layout.x_axis_h)
        .y_label_area_size(layout.y_axis_w);
    if !spec.title.is_empty() {
        builder.caption(&spec.title, text_style(fonts.title));
    }
    let x_span = x.end - x.start;
    let y_span = {
        let r = y.range();
        r.end - r.start
    };
    let mut chart = builder.build_cartesian_2d(x, y)?;
    let log_labels = |v: &f64| format_log_tick(*v);
    let linear_labels = |v: &f64| compact(snap_zero(*v, y_span));
    let x_labels = |v: &f64| compact(snap_zero(*v, x_span));
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(spec.x_label.as_str())
        .y_desc(spec.y_label.as_str())
        .label_style(text_style(fonts.tick))
        .axis_desc_style(text_style(fonts.label))
        .bold_line_style(RGBColor(215, 215, 215).stroke_width(1))
        .light_line_style(RGBColor(240, 240, 240).stroke_width(1))
        .x_labels(8)
        .y_labels(if spec.log_y { 10 } else { 7 })
        .x_max_light_lines(4)
        .y_max_light_lines(if spec.log_y { 9 } else { 4 })
        .x_label_formatter(&x_labels);
    if spec.log_y {
        mesh.y_label_formatter(&log_labels);
    } else {
        mesh.y_label_formatter(&linear_labels);
    }
    mesh.draw()?;

    for s in series.iter().filter(|s| s.band.len() >= 3) {
        chart.draw_series(std::iter::once(Polygon::new(
            s.band.clone(),
            s.colour.mix(0.22).filled(),
        )))?;
    }
    let width = fonts.px(2.2).max(2) as u32;
    let mut labelled = false;
    for s in series {
        let style = s.colour.stroke_width(width);
        let drawn = if s.dashed {
            let (dash, gap) = (fonts.px(9.0), fonts.px(5.0));
            chart.draw_series(
                s.pieces
                    .iter()
                    .flat_map(|p| DashedLineSeries::new(p.clone(), dash, gap, style)),
            )?
        } else {
            chart.draw_series(s.pieces.iter().map(|p| PathElement::new(p.clone(), style)))?
        };
        if !s.label.is_empty() {
            labelled = true;
            let legend_style = s.colour.stroke_width(width);
            let len = fonts.px(24.0);
            drawn
                .label(s.label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + len, y)], legend_style));
        }
    }
    let (x_axis, y_axis) = (chart.x_range(), chart.y_range());
    let marked: Vec<(f64, f64)> = spec
        .points
        .iter()
        .copied()
        .filter(|&(x, y)| {
            x.is_finite()
                && y.is_finite()
                && (x_axis.start..=x_axis.end).contains(&x)
                && (y_axis.start..=y_axis.end).contains(&y)
        })
        .collect();
    if !marked.is_empty() {
        let radius = fonts.px(4.5);
        let legend_len = fonts.px(24.0);
        let dot = move |p: (f64, f64)| {
            EmptyElement::at(p)
                + Circle::new((0, 0), radius, POINT_COLOUR.filled())
                + Circle::new((0, 0), radius, WHITE.stroke_width(1))
        };
        let drawn = chart.draw_series(marked.into_iter().map(dot))?;
        if !spec.points_label.is_empty() {
            labelled = true;
            drawn
                .label(spec.points_label.as_str())
                .legend(move |(x, y)| {
                    let centre = (x + legend_len / 2, y);
                    EmptyElement::at(centre)
                        + Circle::new((0, 0), radius, POINT_COLOUR.filled())
                        + Circle::new((0, 0), radius, WHITE.stroke_width(1))
                });
        }
    }
    let position = match spec.legend {
        Legend::UpperRight => Some(SeriesLabelPosition::UpperRight),
        Legend::UpperLeft => Some(SeriesLabelPosition::UpperLeft),
        Legend::LowerRight => Some(SeriesLabelPosition::LowerRight),
        Legend::LowerLeft => Some(SeriesLabelPosition::LowerLeft),
        Legend::Hidden => None,
    };
    if let (true, Some(position)) = (labelled, position) {
        chart
            .configure_series_labels()
            .position(position)
            .margin(fonts.px(10.0))
            .legend_area_size(fonts.px(30.0))
            .label_font(text_style(fonts.tick))
            .background_style(WHITE.mix(0.88))
            .border_style(RGBColor(150, 150, 150))
            .draw()?;
    }
    Ok(())
}

/// A label for a tick on a log axis: plain numbers for 1e-3..1e5, "1e-5" style outside.
fn format_log_tick(v: f64) -> String {
    if !(v.is_finite() && v > 0.0) {
        return String::new();
    }
    compact(v)
}

/// Splits a polyline into the pieces that lie inside `(x_min, x_max, y_min, y_max)`; non-finite
/// points break the line.
fn clip_polyline(points: &[(f64, f64)], bounds: (f64, f64, f64, f64)) -> Vec<Vec<(f64, f64)>> {
    let mut pieces = Vec::new();
    let mut current: Vec<(f64, f64)> = Vec::new();
    let finite = |p: (f64, f64)| p.0.is_finite() && p.1.is_finite();
    for pair in points.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        let clipped = if finite(a) && finite(b) {
            clip_segment(a, b, bounds)
        } else {
            None
        };
        match clipped {
            Some((p, q)) => {
                if current.last() != Some(&p) {
                    if current.len() >= 2 {
                        pieces.push(std::mem::take(&mut current));
                    }
                    current.clear();
                    current.push(p);
                }
                current.push(q);
            }
            None => {
                if current.len() >= 2 {
                    pieces.push(std::mem::take(&mut current));
                }
                current.clear();
            }
        }
    }
    if current.len() >= 2 {
        pieces.push(current);
    }
    pieces
}

/// The part of segment `a`-`b` inside the rectangle (Liang-Barsky), if any.
fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    (x_min, x_max, y_min, y_max): (f64, f64, f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - x_min),
        (dx, x_max - a.0),
        (-dy, a.1 - y_min),
        (dy, y_max - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                if t > t1 {
                    return None;
                }
                t0 = t0.max(t);
            } else {
                if t < t0 {
                    return None;
                }
                t1 = t1.min(t);
            }
        }
    }
    let at = |t: f64| {
        if t == 0.0 {
            a
        } else if t == 1.0 {
            b
        } else {
            (a.0 + t * dx, a.1 + t * dy)
        }
    };
    Some((at(t0), at(t1)))
}

/// A 3-D view of a flight over one map layer, as the top row of the paper's Fig. 6: the map
/// drawn on the ground plane, the flown path, capture sites and the current position above it,
/// and a colour bar for the map.
///
/// World axes are x east, y north, z up (altitude). The ground plane is the bottom of the
/// vertical range; the box is drawn in true horizontal proportions, its height stretched or
/// squashed to between 0.4 and 1 times its larger horizontal side so low flights stay readable.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight3dSpec {
    /// Title above the figure; empty for none.
    pub title: String,
    /// Label of the colour bar (e.g. "biomass"); empty for none.
    pub colorbar_label: String,
    /// Label of the x (east) axis.
    pub x_label: String,
    /// Label of the y (north) axis.
    pub y_label: String,
    /// Label of the vertical axis.
    pub z_label: String,
    /// Value-to-colour mapping of the ground map.
    pub colormap: Colormap,
    /// Fixed colour range (lo, hi); `None` uses the min..max of the finite values.
    pub range: Option<(f64, f64)>,
    /// Image size in pixels.
    pub size: (u32, u32),
    /// Horizontal extent of the box (x_min, x_max, y_min, y_max) in metres; `None` uses the grid
    /// extent. Map cells outside it are cut off; parts of the box off the map stay bare.
    pub bounds: Option<(f64, f64, f64, f64)>,
    /// Vertical range (lo, hi); the map lies at `lo`. `None` spans 0 (or the lowest point, if
    /// lower) to the highest point of the path and markers.
    pub z_range: Option<(f64, f64)>,
    /// The flown path (x, y, z), drawn as a dark line with its shadow on the ground; clipped to
    /// the box, broken at non-finite points.
    pub path: Vec<[f64; 3]>,
    /// Positions (x, y, z) marked with squares and a drop line to the ground, e.g. capture sites.
    /// Points outside the box are not drawn.
    pub points: Vec<[f64; 3]>,
    /// A position marked with a black dot, e.g. where the vehicle is now.
    pub position: Option<[f64; 3]>,
    /// Legend text for the path, the points and the position (top left of the plot); empty
    /// entries are left out, and with all three empty there is no legend.
    pub legend: [String; 3],
    /// Optional hatching of map cells below a threshold.
    pub hatch: Option<Hatch>,
    /// View direction: rotation about the vertical axis in radians; 0 looks north from the south,
    /// positive turns the view so the viewer moves towards the east.
    pub yaw: f64,
    /// View elevation above the horizon in radians (0 side view, pi/2 straight down).
    pub pitch: f64,
}

impl Default for Flight3dSpec {
    /// Empty title and labels, metre axes, viridis, data range, 1000x800, grid extent, fitted
    /// height, no overlays, a view from the south-east about 30 degrees above the horizon.
    fn default() -> Self {
        Self {
            title: String::new(),
            colorbar_label: String::new(),
            x_label: "x [m]".to_owned(),
            y_label: "y [m]".to_owned(),
            z_label: "altitude [m]".to_owned(),
            colormap: Colormap::Viridis,
            range: None,
            size: (1000, 800),
            bounds: None,
            z_range: None,
            path: Vec::new(),
            points: Vec::new(),
            position: None,
            legend: Default::default(),
            hatch: None,
            yaw: 0.6,
            pitch: 0.5,
        }
    }
}

/// Writes a 3-D view of a flight over a map layer to `path` as a PNG of `spec.size` pixels (see
/// [`Flight3dSpec`]). `values` holds one value per grid cell in grid index order.
pub fn flight_3d_png(
    path: &Path,
    grid: &Grid,
    values: &[f64],
    spec: &Flight3dSpec,
) -> Result<(), FigureError> {
    let (rgb, _) = render_rgb(spec.size, |root| draw_flight_3d(root, grid, values, spec))?;
    write_png(path, spec.size, &rgb)
}

/// The plotters coordinate of a world point: plotters' second axis is the vertical one, and its
/// third runs towards the viewer, so north is negated to keep the view un-mirrored.
fn plot3(p: [f64; 3]) -> (f64, f64, f64) {
    (p[0], p[2], -p[1])
}

/// The 3-D box of a flight figure: (lo, hi) corners in world coordinates.
type Box3 = ([f64; 3], [f64; 3]);

/// Draws a [`Flight3dSpec`] figure filling `area`.
fn draw_flight_3d<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    grid: &Grid,
    values: &[f64],
    spec: &Flight3dSpec,
) -> Result<(), FigureError> {
    let cells = check_grid(grid)?;
    if values.len() != cells {
        return Err(FigureError::LengthMismatch {
            what: "map values vs grid cells",
            expected: cells,
            actual: values.len(),
        });
    }
    let mask = match &spec.hatch {
        None => None,
        Some(hatch) => {
            let source = hatch.values.as_deref().unwrap_or(values);
            if source.len() != cells {
                return Err(FigureError::LengthMismatch {
                    what: "hatch values vs grid cells",
                    expected: cells,
                    actual: source.len(),
                });
            }
            Some(
                source
                    .iter()
                    .map(|v| *v < hatch.threshold)
                    .collect::<Vec<_>>(),
            )
        }
    };
    let (lo, hi) = value_range(values, spec.range)?;
    let extent = grid.extent();
    let (x0, x1, y0, y1) = spec.bounds.unwrap_or(extent);
    let (z0, z1) = match spec.z_range {
        Some(range) => range,
        None => {
            let heights = spec
                .path
                .iter()
                .chain(&spec.points)
                .chain(spec.position.as_ref())
                .map(|p| p[2]);
            let (a, b) = finite_min_max(heights).unwrap_or((0.0, 1.0));
            widen_if_flat(a.min(0.0), b.max(0.0))
        }
    };
    for (a, b) in [(x0, x1), (y0, y1), (z0, z1)] {
        if !usable_span(a, b) {
            return Err(FigureError::InvalidRange { lo: a, hi: b });
        }
    }
    let bx: Box3 = ([x0, y0, z0], [x1, y1, z1]);

    let fonts = Fonts::for_area(area.dim_in_pixel(), (1000.0, 800.0));
    let tick_style = text_style(fonts.tick);
    area.fill(&WHITE)?;
    let body = if spec.title.is_empty() {
        area.clone()
    } else {
        area.titled(&spec.title, text_style(fonts.title))?
    };
    let (body_w, body_h) = body.dim_in_pixel();
    let (body_w, body_h) = (body_w as i32, body_h as i32);

    // Colour bar column on the right, as in the 2-D maps.
    let (ticks, step) = nice_ticks(lo, hi, 6);
    let tick_labels: Vec<String> = ticks.iter().map(|&v| format_tick(v, step)).collect();
    let widest_bar_tick = tick_labels
        .iter()
        .map(|t| text_width(&body, t, &tick_style))
        .max()
        .unwrap_or(0);
    let bar = ColourBarGeometry {
        gap: fonts.px(10.0),
        width: fonts.px(24.0),
        tick_len: fonts.px(6.0),
        text_gap: fonts.px(5.0),
    };
    let label_w = if spec.colorbar_label.is_empty() {
        0
    } else {
        (fonts.label * 1.6).round() as i32
    };
    let bar_column = (bar.gap
        + bar.width
        + bar.tick_len
        + bar.text_gap
        + widest_bar_tick
        + label_w
        + fonts.px(10.0))
    .min(body_w / 2);
    let (plot_area, bar_area) = body.split_horizontally(body_w - bar_column);

    // Box proportions in (large, to keep integer rounding invisible) 3-D pixel units.
    const BASE: f64 = 10_000.0;
    let (wx, wy, wz) = (x1 - x0, y1 - y0, z1 - z0);
    let k = BASE / wx.max(wy);
    let size3 = (
        (wx * k).round().max(1.0) as i32,
        (wz * k).clamp(0.4 * BASE, BASE).round() as i32,
        (wy * k).round().max(1.0) as i32,
    );
    let pivot = (size3.0 / 2, size3.1 / 2, size3.2 / 2);
    let mut chart = ChartBuilder::on(&plot_area).build_cartesian_3d(x0..x1, z0..z1, -y1..-y0)?;
    chart.set_3d_pixel_range(size3);
    let (yaw, pitch) = (spec.yaw, spec.pitch);
    if !(yaw.is_finite() && pitch.is_finite()) {
        return Err(FigureError::InvalidRange { lo: yaw, hi: pitch });
    }
    chart.with_projection(|mut pb| {
        pb.yaw = yaw;
        pb.pitch = pitch;
        pb.scale = 1.0;
        pb.set_pivot(pivot, (0, 0));
        pb.into_matrix()
    });

    // Fit the projected box into the plot area, leaving room for ticks and axis labels.
    let corners = box_corners(&bx);
    let projected: Vec<(i32, i32)> = corners
        .iter()
        .map(|&c| chart.as_coord_spec().translate(&plot3(c)))
        .collect();
    let (min_x, max_x) = min_max_i32(projected.iter().map(|p| p.0));
    let (min_y, max_y) = min_max_i32(projected.iter().map(|p| p.1));
    let (box_w, box_h) = (
        f64::from(max_x - min_x).max(1.0),
        f64::from(max_y - min_y).max(1.0),
    );
    let widest_axis_tick = [x0, x1, y0, y1, z0, z1]
        .iter()
        .map(|&v| text_width(&body, &format!("-{}0", compact(v)), &tick_style))
        .max()
        .unwrap_or(0);
    let tick_size = fonts.px(6.0);
    let pad_x = 2 * tick_size + widest_axis_tick + (fonts.label * 2.2).round() as i32;
    let pad_y = 2 * tick_size + (fonts.tick * 1.4 + fonts.label * 2.2).round() as i32;
    let (px_range, py_range) = chart.plotting_area().get_pixel_range();
    let avail_w = f64::from(px_range.end - px_range.start - 2 * pad_x);
    let avail_h = f64::from(py_range.end - py_range.start - 2 * pad_y);
    if avail_w < 16.0 || avail_h < 16.0 {
        let (width, height) = area.dim_in_pixel();
        return Err(FigureError::InvalidSize { width, height });
    }
    let scale = (avail_w / box_w).min(avail_h / box_h);
    let centre = (
        f64::from(px_range.start + px_range.end) / 2.0,
        f64::from(py_range.start + py_range.end) / 2.0,
    );
    let after = (
        (centre.0 - scale * f64::from(min_x + max_x) / 2.0).round() as i32,
        (centre.1 - scale * f64::from(min_y + max_y) / 2.0).round() as i32,
    );
    chart.with_projection(|mut pb| {
        pb.yaw = yaw;
        pb.pitch = pitch;
        pb.scale = scale;
        pb.set_pivot(pivot, after);
        pb.into_matrix()
    });

    // Axes: back panels with grid lines, ticks on the near edges.
    let x_fmt = |v: &f64| compact(snap_zero(*v, wx));
    let z_fmt = |v: &f64| compact(snap_zero(*v, wz));
    let y_fmt = |v: &f64| compact(snap_zero(-*v, wy));
    chart
        .configure_axes()
        .label_style(tick_style.clone())
        .tick_size(tick_size)
        .x_labels(6)
        .y_labels(6)
        .z_labels(6)
        .max_light_lines(1)
        .axis_panel_style(RGBColor(244, 244, 244).filled())
        .bold_grid_style(RGBColor(205, 205, 205).stroke_width(1))
        .x_formatter(&x_fmt)
        .y_formatter(&z_fmt)
        .z_formatter(&y_fmt)
        .draw()?;

    // The map on the ground, pixel by pixel through the inverse of the ground plane's projection.
    draw_ground(
        &chart,
        grid,
        values,
        mask.as_deref(),
        (lo, hi),
        spec.colormap,
        &bx,
        &fonts,
    )?;
    let ground = [
        [x0, y0, z0],
        [x1, y0, z0],
        [x1, y1, z0],
        [x0, y1, z0],
        [x0, y0, z0],
    ];
    chart.draw_series(std::iter::once(PathElement::new(
        ground.iter().map(|&p| plot3(p)).collect::<Vec<_>>(),
        RGBColor(90, 90, 90).stroke_width(1),
    )))?;

    // Shadow of the path and drop lines of the markers, then the path and the markers.
    let pieces = clip_polyline_3d(&spec.path, &bx);
    for piece in &pieces {
        let shadow: Vec<_> = piece.iter().map(|p| plot3([p[0], p[1], z0])).collect();
        chart.draw_series(std::iter::once(PathElement::new(
            shadow,
            RGBColor(30, 30, 30)
                .mix(0.45)
                .stroke_width(fonts.px(1.5) as u32),
        )))?;
    }
    let inside =
        |p: &&[f64; 3]| (0..3).all(|i| p[i].is_finite() && (bx.0[i]..=bx.1[i]).contains(&p[i]));
    let marked: Vec<[f64; 3]> = spec.points.iter().filter(inside).copied().collect();
    for p in &marked {
        chart.draw_series(std::iter::once(PathElement::new(
            vec![plot3(*p), plot3([p[0], p[1], z0])],
            RGBColor(60, 60, 60).mix(0.5).stroke_width(1),
        )))?;
    }
    for piece in pieces {
        let line: Vec<_> = piece.into_iter().map(plot3).collect();
        chart.draw_series(std::iter::once(PathElement::new(
            line.clone(),
            WHITE.stroke_width(fonts.px(5.0) as u32),
        )))?;
        chart.draw_series(std::iter::once(PathElement::new(
            line,
            PATH_COLOUR.stroke_width(fonts.px(2.0) as u32),
        )))?;
    }
    let half = fonts.px(4.5);
    for p in &marked {
        chart.draw_series(std::iter::once(
            EmptyElement::at(plot3(*p))
                + Rectangle::new([(-half, -half), (half, half)], POINT_COLOUR.filled())
                + Rectangle::new([(-half, -half), (half, half)], WHITE.stroke_width(1)),
        ))?;
    }
    if let Some(p) = spec.position.as_ref().filter(|p| inside(p)) {
        let r = fonts.px(6.0);
        chart.draw_series(std::iter::once(
            EmptyElement::at(plot3(*p))
                + Circle::new((0, 0), r, BLACK.filled())
                + Circle::new((0, 0), r, WHITE.stroke_width(1)),
        ))?;
    }

    draw_axis_labels_3d(&chart, &bx, spec, tick_size, widest_axis_tick, &fonts)?;
    draw_flight_legend(
        &chart.plotting_area().strip_coord_spec(),
        &spec.legend,
        &fonts,
    )?;

    // Colour bar, centred vertically.
    let bar_h = (body_h * 3 / 5).max(1);
    draw_colour_bar(
        &bar_area,
        &bar,
        ((body_h - bar_h) / 2, bar_h),
        spec.colormap,
        (lo, hi),
        ticks.iter().copied().zip(tick_labels),
        &spec.colorbar_label,
        &fonts,
    )?;
    Ok(())
}

/// The 3-D chart type of flight figures.
type Chart3d<'a, DB> =
    ChartContext<'a, DB, Cartesian3d<RangedCoordf64, RangedCoordf64, RangedCoordf64>>;

/// The eight corners of a box.
fn box_corners((lo, hi): &Box3) -> [[f64; 3]; 8] {
    let mut out = [[0.0; 3]; 8];
    for (i, c) in out.iter_mut().enumerate() {
        for (axis, v) in c.iter_mut().enumerate() {
            *v = if i >> axis & 1 == 0 {
                lo[axis]
            } else {
                hi[axis]
            };
        }
    }
    out
}

/// Min and max of some integers ((0, 0) for none).
fn min_max_i32(values: impl Iterator<Item = i32>) -> (i32, i32) {
    values
        .fold(None, |acc: Option<(i32, i32)>, v| match acc {
            None => Some((v, v)),
            Some((a, b)) => Some((a.min(v), b.max(v))),
        })
        .unwrap_or((0, 0))
}

/// Paints the map onto the ground plane (the bottom of the box): every pixel of the projected
/// ground is mapped back to world x, y and coloured by the cell there.
#[allow(clippy::too_many_arguments)]
fn draw_ground<DB: DrawingBackend>(
    chart: &Chart3d<'_, DB>,
    grid: &Grid,
    values: &[f64],
    mask: Option<&[bool]>,
    (lo, hi): (f64, f64),
    colormap: Colormap,
    (blo, bhi): &Box3,
    fonts: &Fonts,
) -> Result<(), FigureError> {
    let coord = chart.as_coord_spec();
    let project = |x: f64, y: f64| {
        let (u, v) = coord.translate(&plot3([x, y, blo[2]]));
        (f64::from(u), f64::from(v))
    };
    let o = project(blo[0], blo[1]);
    let ex = project(bhi[0], blo[1]);
    let ey = project(blo[0], bhi[1]);
    // Screen offset per metre along x and along y.
    let (wx, wy) = (bhi[0] - blo[0], bhi[1] - blo[1]);
    let a = ((ex.0 - o.0) / wx, (ex.1 - o.1) / wx);
    let b = ((ey.0 - o.0) / wy, (ey.1 - o.1) / wy);
    let det = a.0 * b.1 - a.1 * b.0;
    if !det.is_finite() || det.abs() < 1e-3 {
        return Ok(()); // Seen edge-on: the ground is a line, nothing to paint.
    }
    let far = project(bhi[0], bhi[1]);
    let xs = [o.0, ex.0, ey.0, far.0];
    let ys = [o.1, ex.1, ey.1, far.1];
    let plot = chart.plotting_area().strip_coord_spec();
    let (base_x, base_y) = plot.get_base_pixel();
    let (pxr, pyr) = plot.get_pixel_range();
    let u0 = (xs.iter().copied().fold(f64::INFINITY, f64::min).floor() as i32).max(pxr.start);
    let u1 = (xs.iter().copied().fold(f64::NEG_INFINITY, f64::max).ceil() as i32).min(pxr.end);
    let v0 = (ys.iter().copied().fold(f64::INFINITY, f64::min).floor() as i32).max(pyr.start);
    let v1 = (ys.iter().copied().fold(f64::NEG_INFINITY, f64::max).ceil() as i32).min(pyr.end);
    let (gx0, gx1, gy0, gy1) = grid.extent();
    let hatch_period = fonts.px(11.0).max(5);
    let hatch_width = fonts.px(1.5).max(1);
    for v in v0..v1 {
        for u in u0..u1 {
            let (du, dv) = (f64::from(u) + 0.5 - o.0, f64::from(v) + 0.5 - o.1);
            let dx = (du * b.1 - dv * b.0) / det;
            let dy = (a.0 * dv - a.1 * du) / det;
            if !((0.0..=wx).contains(&dx) && (0.0..=wy).contains(&dy)) {
                continue;
            }
            let (x, y) = (blo[0] + dx, blo[1] + dy);
            if !((gx0..gx1).contains(&x) && (gy0..gy1).contains(&y)) {
                continue;
            }
            let row = cell_index(y - gy0, grid.resolution_m, grid.rows);
            let col = cell_index(x - gx0, grid.resolution_m, grid.cols);
            let index = row * grid.cols + col;
            let value = values[index];
            let mut colour = if value.is_finite() {
                colormap.colour((value - lo) / (hi - lo))
            } else {
                MISSING
            };
            if mask.is_some_and(|m| m[index]) {
                colour = blend(colour, WHITE, 0.4);
                if (u + v).rem_euclid(hatch_period) < hatch_width {
                    colour = blend(colour, HATCH_LINE, 0.6);
                }
            }
            plot.draw_pixel((u - base_x, v - base_y), &colour)?;
        }
    }
    Ok(())
}

/// An edge of the 3-D box in plotters coordinates: (start, end).
type Edge3 = ([f64; 3], [f64; 3]);

/// Names the three axes next to their tick labels, on the edges plotters put the ticks on.
fn draw_axis_labels_3d<DB: DrawingBackend>(
    chart: &Chart3d<'_, DB>,
    bx: &Box3,
    spec: &Flight3dSpec,
    tick_size: i32,
    widest_tick: i32,
    fonts: &Fonts,
) -> Result<(), FigureError> {
    let coord = chart.as_coord_spec();
    // Plotters' axis order: 0 = x, 1 = vertical, 2 = north (negated); work in its coordinates.
    let lo3 = plot3(bx.0);
    let hi3 = plot3(bx.1);
    let (lo, hi) = ([lo3.0, lo3.1, hi3.2], [hi3.0, hi3.1, lo3.2]);
    let at = |p: [f64; 3]| (p[0], p[1], p[2]);
    let depth = |p: [f64; 3]| coord.depth(&at(p));
    // Each back panel sits at the end of its axis farther from the viewer.
    let panel: Vec<f64> = (0..3)
        .map(|i| {
            let mut c = lo;
            c[i] = hi[i];
            if depth(lo) >= depth(c) { lo[i] } else { hi[i] }
        })
        .collect();
    let (pxr, pyr) = chart.plotting_area().get_pixel_range();
    let (x_mid, y_mid) = ((pxr.start + pxr.end) / 2, (pyr.start + pyr.end) / 2);
    let labels = [&spec.x_label, &spec.z_label, &spec.y_label];
    let plot = chart.plotting_area().strip_coord_spec();
    let (base_x, base_y) = plot.get_base_pixel();
    for (axis, label) in labels.iter().enumerate() {
        if label.is_empty() {
            continue;
        }
        // The candidate edges: on a back panel of each other axis, either end of the third.
        // (sort key: depth, then screen height; start; end) of the best edge so far.
        let mut best: Option<((i32, i32), Edge3)> = None;
        for i in (0..3).filter(|&i| i != axis) {
            let j = 3 - axis - i;
            for end in [lo[j], hi[j]] {
                let mut s = [0.0; 3];
                s[i] = panel[i];
                s[j] = end;
                s[axis] = lo[axis];
                let mut e = s;
                e[axis] = hi[axis];
                let key = (
                    depth(s) + depth(e),
                    coord.translate(&at(s)).1 + coord.translate(&at(e)).1,
                );
                if best.is_none_or(|(k, _)| key < k) {
                    best = Some((key, (s, e)));
                }
            }
        }
        let Some((_, (s, e))) = best else { continue };
        let begin = coord.translate(&at(s));
        let end = coord.translate(&at(e));
        let axis_dir = (end.0 - begin.0, end.1 - begin.1);
        let x_dir = if begin.0 < x_mid { -1 } else { 1 };
        let y_dir = if begin.1 < y_mid { -1 } else { 1 };
        let horizontal = (x_dir * axis_dir.0).abs() < (y_dir * axis_dir.1).abs();
        let mid = ((begin.0 + end.0) / 2, (begin.1 + end.1) / 2);
        let gap = fonts.px(8.0);
        let (pos, style) = if horizontal {
            let offset = 2 * tick_size + widest_tick + gap;
            let x = mid.0 + x_dir * (offset + (fonts.label * 0.6).round() as i32);
            let style = text_style(fonts.label).pos(Pos::new(HPos::Center, VPos::Center));
            let style = if axis == 1 {
                style.transform(FontTransform::Rotate270)
            } else {
                style
            };
            ((x, mid.1), style)
        } else {
            let offset = 2 * tick_size + (fonts.tick * 1.3).round() as i32 + gap;
            let v = if y_dir < 0 { VPos::Bottom } else { VPos::Top };
            let style = text_style(fonts.label).pos(Pos::new(HPos::Center, v));
            ((mid.0, mid.1 + y_dir * offset), style)
        };
        plot.draw_text(label, &style, (pos.0 - base_x, pos.1 - base_y))?;
    }
    Ok(())
}

/// The legend of a flight figure in the top left corner of `area`: a path sample, a square and
/// a dot, each with its text (empty texts are skipped).
fn draw_flight_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    texts: &[String; 3],
    fonts: &Fonts,
) -> Result<(), FigureError> {
    let entries: Vec<(usize, &String)> = texts
        .iter()
        .enumerate()
        .filter(|(_, t)| !t.is_empty())
        .collect();
    if entries.is_empty() {
        return Ok(());
    }
    let style = text_style(fonts.tick).pos(Pos::new(HPos::Left, VPos::Center));
    let (pad, glyph, line_h) = (
        fonts.px(8.0),
        fonts.px(26.0),
        (fonts.tick * 1.7).round() as i32,
    );
    let widest = entries
        .iter()
        .map(|(_, t)| text_width(area, t, &style))
        .max()
        .unwrap_or(0);
    let (x0, y0) = (fonts.px(6.0), fonts.px(6.0));
    let width = 3 * pad + glyph + widest;
    let height = 2 * pad + line_h * entries.len() as i32;
    area.draw(&Rectangle::new(
        [(x0, y0), (x0 + width, y0 + height)],
        WHITE.mix(0.9).filled(),
    ))?;
    area.draw(&Rectangle::new(
        [(x0, y0), (x0 + width, y0 + height)],
        RGBColor(150, 150, 150).stroke_width(1),
    ))?;
    let half = fonts.px(4.5);
    for (row, (kind, text)) in entries.into_iter().enumerate() {
        let y = y0 + pad + line_h * row as i32 + line_h / 2;
        let (gx, gc) = (x0 + pad, x0 + pad + glyph / 2);
        match kind {
            0 => {
                area.draw(&PathElement::new(
                    vec![(gx, y), (gx + glyph, y)],
                    PATH_COLOUR.stroke_width(fonts.px(2.0) as u32),
                ))?;
            }
            1 => {
                let corners = [(gc - half, y - half), (gc + half, y + half)];
                area.draw(&Rectangle::new(corners, POINT_COLOUR.filled()))?;
                area.draw(&Rectangle::new(corners, WHITE.stroke_width(1)))?;
            }
            _ => area.draw(&Circle::new((gc, y), fonts.px(6.0), BLACK.filled()))?,
        }
        area.draw_text(text, &style, (gx + glyph + pad, y))?;
    }
    Ok(())
}

/// Splits a 3-D polyline into the pieces inside the box; non-finite points break the line.
fn clip_polyline_3d(points: &[[f64; 3]], bx: &Box3) -> Vec<Vec<[f64; 3]>> {
    let mut pieces = Vec::new();
    let mut current: Vec<[f64; 3]> = Vec::new();
    let finite = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
    for pair in points.windows(2) {
        let clipped = if finite(&pair[0]) && finite(&pair[1]) {
            clip_segment_3d(pair[0], pair[1], bx)
        } else {
            None
        };
        match clipped {
            Some((p, q)) => {
                if current.last() != Some(&p) {
                    if current.len() >= 2 {
                        pieces.push(std::mem::take(&mut current));
                    }
                    current.clear();
                    current.push(p);
                }
                current.push(q);
            }
            None => {
                if current.len() >= 2 {
                    pieces.push(std::mem::take(&mut current));
                }
                current.clear();
            }
        }
    }
    if current.len() >= 2 {
        pieces.push(current);
    }
    pieces
}

/// The part of segment `a`-`b` inside the box (Liang-Barsky in three dimensions), if any.
fn clip_segment_3d(a: [f64; 3], b: [f64; 3], (lo, hi): &Box3) -> Option<([f64; 3], [f64; 3])> {
    let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for i in 0..3 {
        for (p, q) in [(-d[i], a[i] - lo[i]), (d[i], hi[i] - a[i])] {
            if p == 0.0 {
                if q < 0.0 {
                    return None;
                }
            } else {
                let t = q / p;
                if p < 0.0 {
                    if t > t1 {
                        return None;
                    }
                    t0 = t0.max(t);
                } else {
                    if t < t0 {
                        return None;
                    }
                    t1 = t1.min(t);
                }
            }
        }
    }
    let at = |t: f64| {
        if t == 0.0 {
            a
        } else if t == 1.0 {
            b
        } else {
            [a[0] + t * d[0], a[1] + t * d[1], a[2] + t * d[2]]
        }
    };
    Some((at(t0), at(t1)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scratch directory removed when dropped (also when a test fails).
    struct TempDir(PathBuf);

    impl TempDir {
        /// Creates a fresh folder for the test `name` under the system temp dir.
        fn new(name: &str) -> Self {
            let dir = std::env::temp_dir()
                .join(format!("terrain-sim-figures-{}-{name}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            Self(dir)
        }

        /// A path inside the folder.
        fn file(&self, name: &str) -> PathBuf {
            self.0.join(name)
        }
    }

    impl Drop for TempDir {
        /// Removes the folder and everything in it.
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    /// Decoded RGB image.
    struct Image {
        width: u32,
        height: u32,
        rgb: Vec<u8>,
    }

    impl Image {
        /// The RGB value at pixel (x, y).
        fn pixel(&self, x: i32, y: i32) -> (u8, u8, u8) {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            (self.rgb[i], self.rgb[i + 1], self.rgb[i + 2])
        }

        /// How many different colours the image uses.
        fn distinct_colours(&self) -> usize {
            let mut seen = std::collections::HashSet::new();
            for p in self.rgb.chunks_exact(3) {
                seen.insert((p[0], p[1], p[2]));
            }
            seen.len()
        }
    }

    /// Decodes a PNG file, checking it is 8-bit RGB.
    fn decode(path: &Path) -> Image {
        let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
        let mut reader = png::Decoder::new(file).read_info().unwrap();
        let mut rgb = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut rgb).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        rgb.truncate(info.buffer_size());
        Image {
            width: info.width,
            height: info.height,
            rgb,
        }
    }

    /// Whether every channel of `a` is within `tolerance` of `b`.
    fn close(a: (u8, u8, u8), b: RGBColor, tolerance: i32) -> bool {
        (i32::from(a.0) - i32::from(b.0)).abs() <= tolerance
            && (i32::from(a.1) - i32::from(b.1)).abs() <= tolerance
            && (i32::from(a.2) - i32::from(b.2)).abs() <= tolerance
    }

    /// The paper's 40 x 40 grid of 0.75 m cells centred on the origin.
    fn paper_grid() -> Grid {
        Grid::new(40, 40, 0.75, -14.25, -14.25)
    }

    /// A smooth field with a blob in the north-east and values in 0..1.
    fn field(grid: &Grid) -> Vec<f64> {
        grid.centres()
            .iter()
            .map(|&(x, y)| {
                let d2 = (x - 6.0).powi(2) + (y - 5.0).powi(2);
                (0.15 + 0.85 * (-d2 / 40.0).exp()).clamp(0.0, 1.0)
            })
            .collect()
    }

    /// A biomass-style map spec with every overlay, hatched by `values` below 0.4.
    fn sample_map_spec(values: &[f64]) -> MapSpec {
        MapSpec {
            title: "Map mean, t = 120 s".to_owned(),
            colorbar_label: "biomass".to_owned(),
            colormap: Colormap::BrownGreen,
            range: Some((0.0, 1.0)),
            points: vec![(-10.0, -10.0), (0.0, -4.0), (8.0, 6.0), (30.0, 30.0)],
            path: vec![
                (-20.0, -10.0),
                (-10.0, -10.0),
                (0.0, -4.0),
                (8.0, 6.0),
                (12.0, 12.0),
            ],
            hatch: Some(Hatch {
                threshold: 0.4,
                values: Some(values.to_vec()),
            }),
            ..MapSpec::default()
        }
    }

    /// Two decaying curves with bands, one dashed, as for Tr(P) against time.
    fn sample_series() -> Vec<Series> {
        let t: Vec<f64> = (0..=50).map(|i| f64::from(i) * 4.0).collect();
        let curve = |scale: f64, rate: f64| -> Vec<(f64, f64)> {
            t.iter()
                .map(|&t| (t, 5.0 + scale * (-rate * t).exp()))
                .collect()
        };
        let band = |points: &[(f64, f64)]| -> Vec<(f64, f64, f64)> {
            points.iter().map(|&(t, y)| (t, y * 0.7, y * 1.3)).collect()
        };
        let a = curve(600.0, 0.03);
        let b = curve(600.0, 0.015);
        vec![
            Series::new("CMA-ES", 0, a.clone()).with_band(band(&a)),
            Series::new("lawnmower", 1, b.clone())
                .with_band(band(&b))
                .dashed(),
        ]
    }

    /// A map with every overlay encodes to a PNG of the requested size with real content.
    #[test]
    fn map_png_writes_a_valid_png() {
        let dir = TempDir::new("map");
        let grid = paper_grid();
        let values = field(&grid);
        let spec = sample_map_spec(&values);
        let path = dir.file("map.png");
        map_png(&path, &grid, &values, &spec).unwrap();
        let image = decode(&path);
        assert_eq!((image.width, image.height), (800, 700));
        assert!(
            image.distinct_colours() > 20,
            "the image is (nearly) one colour"
        );
    }

    /// High rows (north) are drawn at the top, high columns (east) at the right, aspect kept.
    #[test]
    fn maps_are_north_up_and_east_right() {
        let grid = Grid::new(10, 12, 1.0, 0.5, -20.0);
        let spec = MapSpec {
            colorbar_label: "value".to_owned(),
            ..MapSpec::default()
        };
        let high = Colormap::Viridis.colour(1.0);
        let low = Colormap::Viridis.colour(0.0);

        // Value grows with the row index: the last row (highest y, north) must be at the top.
        let by_row: Vec<f64> = (0..grid.cells())
            .map(|i| grid.row_col(i).0 as f64)
            .collect();
        let (rgb, rect) =
            render_rgb(spec.size, |root| draw_map(root, &grid, &by_row, &spec)).unwrap();
        let image = Image {
            width: spec.size.0,
            height: spec.size.1,
            rgb,
        };
        let (x_mid, h) = ((rect.x.start + rect.x.end) / 2, rect.y.len() as i32);
        let near_top = image.pixel(x_mid, rect.y.start + h / 20);
        let near_bottom = image.pixel(x_mid, rect.y.end - 1 - h / 20);
        assert!(
            close(near_top, high, 3),
            "top of the plot is {near_top:?}, expected {high:?}"
        );
        assert!(
            close(near_bottom, low, 3),
            "bottom is {near_bottom:?}, expected {low:?}"
        );

        // Value grows with the column index: the last column (highest x, east) must be on the right.
        let by_col: Vec<f64> = (0..grid.cells())
            .map(|i| grid.row_col(i).1 as f64)
            .collect();
        let (rgb, rect) =
            render_rgb(spec.size, |root| draw_map(root, &grid, &by_col, &spec)).unwrap();
        let image = Image {
            width: spec.size.0,
            height: spec.size.1,
            rgb,
        };
        let (y_mid, w) = ((rect.y.start + rect.y.end) / 2, rect.x.len() as i32);
        let near_left = image.pixel(rect.x.start + w / 24, y_mid);
        let near_right = image.pixel(rect.x.end - 1 - w / 24, y_mid);
        assert!(
            close(near_left, low, 3),
            "left is {near_left:?}, expected {low:?}"
        );
        assert!(
            close(near_right, high, 3),
            "right is {near_right:?}, expected {high:?}"
        );

        // The aspect ratio is kept: 12 m wide, 10 m high.
        let ratio = rect.x.len() as f64 / rect.y.len() as f64;
        assert!((ratio - 1.2).abs() < 0.02, "aspect ratio {ratio}");
    }

    /// Hatching alters the masked half of a map and leaves the other half untouched.
    #[test]
    fn hatching_changes_only_masked_cells() {
        let grid = Grid::new(10, 10, 1.0, 0.5, 0.5);
        // Left half 0, right half 1; hatch cells below 0.5 (the left half).
        let values: Vec<f64> = (0..grid.cells())
            .map(|i| if grid.row_col(i).1 < 5 { 0.0 } else { 1.0 })
            .collect();
        let plain = MapSpec::default();
        let hatched = MapSpec {
            hatch: Some(Hatch {
                threshold: 0.5,
                values: None,
            }),
            ..MapSpec::default()
        };
        let (a, rect) = render_rgb(plain.size, |r| draw_map(r, &grid, &values, &plain)).unwrap();
        let (b, _) = render_rgb(hatched.size, |r| draw_map(r, &grid, &values, &hatched)).unwrap();
        let differs = |x: i32, y: i32| {
            let i = (y as usize * plain.size.0 as usize + x as usize) * 3;
            a[i..i + 3] != b[i..i + 3]
        };
        let quarter = rect.x.len() as i32 / 4;
        let rows = rect.y.start + 5..rect.y.end - 5;
        assert!(rows.clone().all(|y| differs(rect.x.start + quarter, y)));
        assert!(!rows.clone().any(|y| differs(rect.x.end - quarter, y)));
    }

    /// Linear and log line plots encode, and both curve colours are visible.
    #[test]
    fn line_plot_png_writes_valid_pngs() {
        let dir = TempDir::new("lines");
        let series = sample_series();
        for log_y in [false, true] {
            let spec = LinePlotSpec {
                title: "Uncertainty".to_owned(),
                y_label: "Tr(P)".to_owned(),
                log_y,
                ..LinePlotSpec::default()
            };
            let path = dir.file(&format!("lines-{log_y}.png"));
            line_plot_png(&path, &spec, &series).unwrap();
            let image = decode(&path);
            assert_eq!((image.width, image.height), (900, 500));
            assert!(
                image.distinct_colours() > 10,
                "the image is (nearly) one colour"
            );
            // Both curve colours appear somewhere.
            for colour in [series_colour(0), series_colour(1)] {
                let found = image
                    .rgb
                    .chunks_exact(3)
                    .any(|p| close((p[0], p[1], p[2]), colour, 2));
                assert!(found, "colour {colour:?} missing (log_y = {log_y})");
            }
        }
    }

    /// Panels tile into one image of cols x rows panel sizes; unused cells stay white.
    #[test]
    fn panels_png_writes_a_grid_of_panels() {
        let dir = TempDir::new("panels");
        let grid = paper_grid();
        let mean = field(&grid);
        let variance: Vec<f64> = mean.iter().map(|m| 0.02 * (1.0 - m)).collect();
        let mean_spec = sample_map_spec(&mean);
        let var_spec = MapSpec {
            title: "Variance".to_owned(),
            colorbar_label: "variance".to_owned(),
            ..MapSpec::default()
        };
        let series = sample_series();
        let line_spec = LinePlotSpec {
            y_label: "Tr(P)".to_owned(),
            log_y: true,
            ..LinePlotSpec::default()
        };
        let panels = [
            Panel::Map {
                grid: &grid,
                values: &mean,
                spec: &mean_spec,
            },
            Panel::Map {
                grid: &grid,
                values: &variance,
                spec: &var_spec,
            },
            Panel::Line {
                spec: &line_spec,
                series: &series,
            },
        ];
        let path = dir.file("panels.png");
        panels_png(&path, 2, (480, 420), &panels).unwrap();
        let image = decode(&path);
        assert_eq!((image.width, image.height), (960, 840));
        assert!(image.distinct_colours() > 20);
        // The empty fourth cell stays white.
        assert_eq!(image.pixel(480 + 240, 420 + 210), (255, 255, 255));
    }

    /// Values or hatch values not matching the grid are typed errors and write no file.
    #[test]
    fn length_mismatches_are_errors() {
        let dir = TempDir::new("mismatch");
        let grid = Grid::new(4, 5, 1.0, 0.0, 0.0);
        let path = dir.file("bad.png");
        let err = map_png(&path, &grid, &[0.0; 19], &MapSpec::default()).unwrap_err();
        assert!(matches!(
            err,
            FigureError::LengthMismatch {
                expected: 20,
                actual: 19,
                ..
            }
        ));
        let spec = MapSpec {
            hatch: Some(Hatch {
                threshold: 0.5,
                values: Some(vec![0.0; 21]),
            }),
            ..MapSpec::default()
        };
        let err = map_png(&path, &grid, &[0.0; 20], &spec).unwrap_err();
        assert!(matches!(
            err,
            FigureError::LengthMismatch {
                expected: 20,
                actual: 21,
                ..
            }
        ));
        let panels = [Panel::Map {
            grid: &grid,
            values: &[1.0; 3],
            spec: &spec,
        }];
        assert!(matches!(
            panels_png(&path, 1, (400, 350), &panels),
            Err(FigureError::LengthMismatch { .. })
        ));
        assert!(
            !path.exists(),
            "a failed figure must not leave a file behind"
        );
    }

    /// NaN, infinite, constant and single-point data are drawn without panicking.
    #[test]
    fn nan_and_constant_values_do_not_panic() {
        let dir = TempDir::new("nan");
        let grid = Grid::new(6, 6, 2.0, 1.0, 1.0);
        let path = dir.file("nan.png");
        let mut values = vec![0.3; grid.cells()];
        values[3] = f64::NAN;
        values[7] = f64::INFINITY;
        map_png(&path, &grid, &values, &MapSpec::default()).unwrap();
        let image = decode(&path);
        let missing = image
            .rgb
            .chunks_exact(3)
            .any(|p| close((p[0], p[1], p[2]), MISSING, 0));
        assert!(
            missing,
            "NaN cells should be drawn in the missing-value grey"
        );

        map_png(
            &path,
            &grid,
            &vec![f64::NAN; grid.cells()],
            &MapSpec::default(),
        )
        .unwrap();
        map_png(&path, &grid, &vec![0.0; grid.cells()], &MapSpec::default()).unwrap();

        let series = [Series::new(
            "gappy",
            2,
            vec![
                (0.0, 1.0),
                (1.0, f64::NAN),
                (2.0, 3.0),
                (f64::NAN, 1.0),
                (3.0, 2.0),
                (4.0, 2.5),
            ],
        )
        .with_band(vec![(0.0, f64::NAN, 2.0), (2.0, 2.0, 4.0), (3.0, 1.0, 3.0)])];
        line_plot_png(&path, &LinePlotSpec::default(), &series).unwrap();
        let log = LinePlotSpec {
            log_y: true,
            ..LinePlotSpec::default()
        };
        line_plot_png(&path, &log, &series).unwrap();
        // A single point and a flat line still plot.
        line_plot_png(&path, &log, &[Series::new("one", 0, vec![(1.0, 5.0)])]).unwrap();
        line_plot_png(
            &path,
            &LinePlotSpec::default(),
            &[Series::new("flat", 0, vec![(0.0, 2.0), (1.0, 2.0)])],
        )
        .unwrap();
    }

    /// Absurdly small or lopsided sizes and extreme ranges give errors or images, never panics.
    #[test]
    fn tiny_and_odd_sizes_do_not_panic() {
        let grid = paper_grid();
        let values = field(&grid);
        let map = sample_map_spec(&values);
        let series = sample_series();
        let line = LinePlotSpec {
            title: "A title that is far too long for a small figure".to_owned(),
            y_label: "Tr(P)".to_owned(),
            log_y: true,
            ..LinePlotSpec::default()
        };
        for size in [
            (32, 32),
            (40, 300),
            (300, 40),
            (64, 64),
            (120, 100),
            (2000, 60),
        ] {
            // Errors are fine here, panics are not.
            let _ = render_rgb(size, |r| draw_map(r, &grid, &values, &map));
            let _ = render_rgb(size, |r| draw_line_plot(r, &line, &series));
        }
        let wide = Grid::new(2, 400, 0.5, 0.0, 0.0);
        let stripes: Vec<f64> = (0..wide.cells()).map(|i| (i % 7) as f64).collect();
        render_rgb((800, 700), |r| {
            draw_map(r, &wide, &stripes, &MapSpec::default())
        })
        .unwrap();
        let huge = LinePlotSpec {
            x_range: Some((-1e308, 1e308)),
            ..LinePlotSpec::default()
        };
        assert!(render_rgb((900, 500), |r| draw_line_plot(r, &huge, &series)).is_err());
        let subnormal = [Series::new("tiny", 0, vec![(0.0, 1e-320), (1.0, 1e-310)])];
        let _ = render_rgb((900, 500), |r| draw_line_plot(r, &line, &subnormal));
        let linear = LinePlotSpec::default();
        let _ = render_rgb((900, 500), |r| draw_line_plot(r, &linear, &subnormal));
        let far = [Series::new("far", 0, vec![(1e15, 1.0), (1e15 + 1.0, 2.0)])];
        let _ = render_rgb((900, 500), |r| draw_line_plot(r, &linear, &far));
        let flat_far = [Series::new("flat", 0, vec![(0.0, 1e300), (1.0, 1e300)])];
        let _ = render_rgb((900, 500), |r| draw_line_plot(r, &linear, &flat_far));
        let extreme = vec![-1e308, 1e308, 0.0, 1.0];
        let small = Grid::new(2, 2, 1.0, 0.0, 0.0);
        assert!(render_rgb((800, 700), |r| draw_map(r, &small, &extreme, &map)).is_err());
    }

    /// Empty grids, reversed ranges, zero sizes, empty series, zero columns, bad paths are errors.
    #[test]
    fn bad_inputs_are_errors() {
        let dir = TempDir::new("bad");
        let path = dir.file("bad.png");
        let empty = Grid::new(0, 5, 1.0, 0.0, 0.0);
        assert!(matches!(
            map_png(&path, &empty, &[], &MapSpec::default()),
            Err(FigureError::InvalidGrid(_))
        ));
        let flat = Grid::new(3, 3, 0.0, 0.0, 0.0);
        assert!(matches!(
            map_png(&path, &flat, &[0.0; 9], &MapSpec::default()),
            Err(FigureError::InvalidGrid(_))
        ));
        let grid = Grid::new(3, 3, 1.0, 0.0, 0.0);
        let reversed = MapSpec {
            range: Some((1.0, 0.0)),
            ..MapSpec::default()
        };
        assert!(matches!(
            map_png(&path, &grid, &[0.0; 9], &reversed),
            Err(FigureError::InvalidRange { .. })
        ));
        let tiny = MapSpec {
            size: (0, 700),
            ..MapSpec::default()
        };
        assert!(matches!(
            map_png(&path, &grid, &[0.0; 9], &tiny),
            Err(FigureError::InvalidSize { .. })
        ));
        let spec = LinePlotSpec::default();
        assert!(matches!(
            line_plot_png(&path, &spec, &[]),
            Err(FigureError::EmptyData(_))
        ));
        let nothing = [
            Series::new("empty", 0, vec![]),
            Series::new("nan", 1, vec![(f64::NAN, 1.0)]),
        ];
        assert!(matches!(
            line_plot_png(&path, &spec, &nothing),
            Err(FigureError::EmptyData(_))
        ));
        let log = LinePlotSpec {
            log_y: true,
            ..LinePlotSpec::default()
        };
        let negative = [Series::new("neg", 0, vec![(0.0, -1.0), (1.0, 0.0)])];
        assert!(matches!(
            line_plot_png(&path, &log, &negative),
            Err(FigureError::EmptyData(_))
        ));
        assert!(matches!(
            panels_png(&path, 2, (400, 300), &[]),
            Err(FigureError::EmptyData(_))
        ));
        assert!(matches!(
            panels_png(&path, 0, (400, 300), &[Panel::Blank]),
            Err(FigureError::InvalidLayout(_))
        ));
        let missing_dir = dir.file("no/such/dir/x.png");
        assert!(matches!(
            map_png(&missing_dir, &grid, &[0.0; 9], &MapSpec::default()),
            Err(FigureError::Io { .. })
        ));
        assert!(!path.exists());
    }

    /// Colour ramps run the documented way and clamp out-of-range input.
    #[test]
    fn colormaps_run_from_low_to_high() {
        let lum =
            |c: RGBColor| 0.3 * f64::from(c.0) + 0.59 * f64::from(c.1) + 0.11 * f64::from(c.2);
        assert!(lum(Colormap::Viridis.colour(0.0)) < lum(Colormap::Viridis.colour(1.0)));
        assert!(lum(Colormap::Greens.colour(0.0)) > lum(Colormap::Greens.colour(1.0)));
        let (soil, plants) = (
            Colormap::BrownGreen.colour(0.0),
            Colormap::BrownGreen.colour(1.0),
        );
        assert!(
            soil.0 > soil.2 && soil.0 > plants.0,
            "low end should be brown: {soil:?}"
        );
        assert!(
            plants.1 > plants.0 && plants.1 > plants.2,
            "high end should be green: {plants:?}"
        );
        assert_eq!(
            Colormap::Viridis.colour(-3.0),
            Colormap::Viridis.colour(0.0)
        );
        assert_eq!(Colormap::Viridis.colour(7.0), Colormap::Viridis.colour(1.0));
        assert_eq!(
            Colormap::Viridis.colour(f64::NAN),
            Colormap::Viridis.colour(0.0)
        );
        assert_eq!(Colormap::Viridis.colour(0.5), RGBColor(0x21, 0x90, 0x8c));
    }

    /// Colour-bar ticks are round numbers and labels are short.
    #[test]
    fn ticks_and_labels_are_round() {
        let (ticks, step) = nice_ticks(0.0, 1.0, 6);
        assert_eq!(step, 0.2);
        assert_eq!(ticks.len(), 6);
        assert_eq!(format_tick(ticks[3], step), "0.6");
        let (ticks, step) = nice_ticks(0.0013, 0.0207, 6);
        assert!(ticks.iter().all(|&t| (0.0013..=0.0207).contains(&t)));
        assert_eq!(format_tick(0.005, step), "0.005");
        assert_eq!(compact(2e-5), "2e-5");
        assert_eq!(compact(123456.0), "1.235e5");
        assert_eq!(compact(0.30000000000000004), "0.3");
    }

    /// Overlay polylines are cut at the plot bounds and broken at non-finite points.
    #[test]
    fn polylines_are_clipped_to_the_bounds() {
        let bounds = (0.0, 10.0, 0.0, 10.0);
        let pieces = clip_polyline(
            &[
                (-5.0, 5.0),
                (5.0, 5.0),
                (5.0, 15.0),
                (6.0, 15.0),
                (6.0, 5.0),
            ],
            bounds,
        );
        assert_eq!(
            pieces,
            vec![
                vec![(0.0, 5.0), (5.0, 5.0), (5.0, 10.0)],
                vec![(6.0, 10.0), (6.0, 5.0)]
            ]
        );
        let broken = clip_polyline(
            &[
                (1.0, 1.0),
                (2.0, 2.0),
                (f64::NAN, 0.0),
                (3.0, 3.0),
                (4.0, 4.0),
            ],
            bounds,
        );
        assert_eq!(broken.len(), 2);
        assert!(clip_polyline(&[(20.0, 20.0), (30.0, 30.0)], bounds).is_empty());
    }

    /// A 3-D flight figure with every overlay encodes, shows the map's colours, and odd views,
    /// sizes and overlays give images or errors, never panics.
    #[test]
    fn flight_3d_png_draws_and_survives_odd_input() {
        let dir = TempDir::new("flight3d");
        let grid = paper_grid();
        let values = field(&grid);
        let path: Vec<[f64; 3]> = (0..=200)
            .map(|i| {
                let t = f64::from(i) * 0.05;
                [12.0 * t.cos(), 12.0 * t.sin(), 2.0 + 2.0 * t]
            })
            .collect();
        let spec = Flight3dSpec {
            title: "Flight".to_owned(),
            colorbar_label: "biomass".to_owned(),
            colormap: Colormap::BrownGreen,
            range: Some((0.0, 1.0)),
            bounds: Some((-15.0, 15.0, -15.0, 15.0)),
            z_range: Some((0.0, 26.0)),
            points: path.iter().step_by(20).copied().collect(),
            position: path.last().copied(),
            path,
            legend: ["path".to_owned(), "captures".to_owned(), "now".to_owned()],
            hatch: Some(Hatch {
                threshold: 0.4,
                values: None,
            }),
            ..Flight3dSpec::default()
        };
        let file = dir.file("flight.png");
        flight_3d_png(&file, &grid, &values, &spec).unwrap();
        let image = decode(&file);
        assert_eq!((image.width, image.height), (1000, 800));
        assert!(image.distinct_colours() > 50);
        // The blob's peak (unhatched, value near 1) must be painted on the ground.
        let high = Colormap::BrownGreen.colour(1.0);
        let found = image
            .rgb
            .chunks_exact(3)
            .any(|p| close((p[0], p[1], p[2]), high, 12));
        assert!(found, "the map's high end should be painted on the ground");

        let mut odd = spec.clone();
        for (yaw, pitch) in [(0.0, 0.0), (0.0, std::f64::consts::FRAC_PI_2), (-2.5, -0.4)] {
            odd.yaw = yaw;
            odd.pitch = pitch;
            let _ = render_rgb((1000, 800), |r| draw_flight_3d(r, &grid, &values, &odd));
        }
        let mut gappy = spec.clone();
        gappy.path = vec![
            [0.0, 0.0, 5.0],
            [f64::NAN, 0.0, 5.0],
            [40.0, 40.0, 40.0],
            [-40.0, -40.0, -5.0],
        ];
        gappy.points = vec![[f64::INFINITY, 0.0, 1.0], [100.0, 0.0, 1.0]];
        gappy.z_range = None;
        render_rgb((1000, 800), |r| draw_flight_3d(r, &grid, &values, &gappy)).unwrap();
        let bare = Flight3dSpec::default();
        render_rgb((1000, 800), |r| draw_flight_3d(r, &grid, &values, &bare)).unwrap();
        for size in [(32, 32), (64, 300), (2000, 60)] {
            let _ = render_rgb(size, |r| draw_flight_3d(r, &grid, &values, &spec));
        }
        let reversed = Flight3dSpec {
            bounds: Some((5.0, -5.0, 0.0, 1.0)),
            ..Flight3dSpec::default()
        };
        assert!(matches!(
            render_rgb((1000, 800), |r| draw_flight_3d(
                r, &grid, &values, &reversed
            )),
            Err(FigureError::InvalidRange { .. })
        ));
        assert!(matches!(
            flight_3d_png(&file, &grid, &values[1..], &spec),
            Err(FigureError::LengthMismatch { .. })
        ));
    }

    /// Seen from straight above, the ground map is north up and east right, as the 2-D maps.
    #[test]
    fn flight_3d_ground_is_not_mirrored() {
        let grid = Grid::new(10, 10, 1.0, 0.5, 0.5);
        let spec = Flight3dSpec {
            yaw: 0.0,
            pitch: std::f64::consts::FRAC_PI_2 - 1e-3,
            z_range: Some((0.0, 5.0)),
            ..Flight3dSpec::default()
        };
        let (high, low) = (Colormap::Viridis.colour(1.0), Colormap::Viridis.colour(0.0));
        // Mean pixel position of the colour, left of the colour bar.
        let centroid = |rgb: &[u8], colour: RGBColor| {
            let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
            for (i, p) in rgb.chunks_exact(3).enumerate() {
                let (x, y) = (i % 1000, i / 1000);
                if x < 800 && close((p[0], p[1], p[2]), colour, 2) {
                    sx += x as f64;
                    sy += y as f64;
                    n += 1.0;
                }
            }
            assert!(n > 100.0, "colour {colour:?} barely drawn");
            (sx / n, sy / n)
        };
        let by_row: Vec<f64> = (0..grid.cells())
            .map(|i| grid.row_col(i).0 as f64)
            .collect();
        let (rgb, _) = render_rgb(spec.size, |r| draw_flight_3d(r, &grid, &by_row, &spec)).unwrap();
        let (north, south) = (centroid(&rgb, high), centroid(&rgb, low));
        assert!(
            north.1 + 100.0 < south.1,
            "north {north:?} should be above south {south:?}"
        );
        let by_col: Vec<f64> = (0..grid.cells())
            .map(|i| grid.row_col(i).1 as f64)
            .collect();
        let (rgb, _) = render_rgb(spec.size, |r| draw_flight_3d(r, &grid, &by_col, &spec)).unwrap();
        let (east, west) = (centroid(&rgb, high), centroid(&rgb, low));
        assert!(
            east.0 > west.0 + 100.0,
            "east {east:?} should be right of west {west:?}"
        );
    }

    /// 3-D polylines are cut at the box faces and broken at non-finite points.
    #[test]
    fn polylines_are_clipped_to_the_box() {
        let bx: Box3 = ([0.0, 0.0, 0.0], [10.0, 10.0, 10.0]);
        let pieces = clip_polyline_3d(
            &[
                [-5.0, 5.0, 5.0],
                [5.0, 5.0, 5.0],
                [5.0, 5.0, 15.0],
                [f64::NAN, 0.0, 0.0],
                [1.0, 1.0, 1.0],
                [2.0, 2.0, 2.0],
            ],
            &bx,
        );
        assert_eq!(
            pieces,
            vec![
                vec![[0.0, 5.0, 5.0], [5.0, 5.0, 5.0], [5.0, 5.0, 10.0]],
                vec![[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]],
            ]
        );
        assert!(clip_segment_3d([20.0, 0.0, 0.0], [30.0, 5.0, 5.0], &bx).is_none());
    }

    /// Renders sample figures for eyeballing into `$FIGURES_SAMPLE_DIR` (default: a folder in the
    /// temp dir): `cargo test -p terrain-sim --lib figures -- --ignored`.
    #[test]
    #[ignore = "writes sample figures for manual inspection"]
    fn render_samples() {
        let dir = std::env::var_os("FIGURES_SAMPLE_DIR")
            .map(PathBuf::from)
            .unwrap_or_else(|| std::env::temp_dir().join("terrain-sim-figure-samples"));
        std::fs::create_dir_all(&dir).unwrap();
        let grid = paper_grid();
        let mean = field(&grid);
        let variance: Vec<f64> = mean.iter().map(|m| 0.002 + 0.02 * (1.0 - m)).collect();
        map_png(
            &dir.join("map_mean.png"),
            &grid,
            &mean,
            &sample_map_spec(&mean),
        )
        .unwrap();
        let var_spec = MapSpec {
            title: "Map variance".to_owned(),
            colorbar_label: "variance".to_owned(),
            hatch: Some(Hatch {
                threshold: 0.4,
                values: Some(mean.clone()),
            }),
            ..MapSpec::default()
        };
        map_png(&dir.join("map_variance.png"), &grid, &variance, &var_spec).unwrap();
        let series = sample_series();
        let spec = LinePlotSpec {
            title: "Map uncertainty".to_owned(),
            y_label: "Tr(P)".to_owned(),
            log_y: true,
            ..LinePlotSpec::default()
        };
        line_plot_png(&dir.join("trace_log.png"), &spec, &series).unwrap();
        let altitude = [Series::new(
            "altitude",
            0,
            (0..=100)
                .map(|i| {
                    (
                        f64::from(i) * 2.0,
                        8.0 + 10.0 * (f64::from(i) * 0.1).sin().abs(),
                    )
                })
                .collect(),
        )];
        let alt_spec = LinePlotSpec {
            title: "Altitude".to_owned(),
            y_label: "altitude [m]".to_owned(),
            y_range: Some((0.0, 26.0)),
            legend: Legend::LowerRight,
            ..LinePlotSpec::default()
        };
        line_plot_png(&dir.join("altitude.png"), &alt_spec, &altitude).unwrap();
        let mean_spec = sample_map_spec(&mean);
        let panels = [
            Panel::Map {
                grid: &grid,
                values: &mean,
                spec: &mean_spec,
            },
            Panel::Map {
                grid: &grid,
                values: &variance,
                spec: &var_spec,
            },
            Panel::Line {
                spec: &spec,
                series: &series,
            },
            Panel::Line {
                spec: &alt_spec,
                series: &altitude,
            },
        ];
        panels_png(&dir.join("panels.png"), 2, (560, 480), &panels).unwrap();
        let mut gappy = mean.clone();
        for v in gappy.iter_mut().skip(5).step_by(37) {
            *v = f64::NAN;
        }
        let gappy_spec = MapSpec {
            title: "Ground truth with missing cells".to_owned(),
            colorbar_label: "biomass".to_owned(),
            colormap: Colormap::Greens,
            ..MapSpec::default()
        };
        map_png(&dir.join("map_gaps.png"), &grid, &gappy, &gappy_spec).unwrap();
    }
}
