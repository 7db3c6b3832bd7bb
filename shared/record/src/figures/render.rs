//! Rendering to pixels and files, and the checks and text helpers every figure shares.

use super::*;

/// Registers the embedded font with plotters, once per process.
pub(crate) fn ensure_font() -> Result<(), FigureError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()
    });
    if ok { Ok(()) } else { Err(FigureError::Font) }
}

/// Rejects image sizes that are degenerate or absurdly large.
pub(crate) fn check_size((width, height): (u32, u32)) -> Result<(), FigureError> {
    if width < MIN_SIDE || height < MIN_SIDE || u64::from(width) * u64::from(height) > MAX_PIXELS {
        return Err(FigureError::InvalidSize { width, height });
    }
    Ok(())
}

/// Draws with `draw` onto a white RGB canvas of `size` and returns the raw RGB bytes (row-major,
/// 3 bytes per pixel) with whatever `draw` returned.
pub(crate) fn render_rgb<T>(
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
pub(crate) fn write_png(
    path: &Path,
    (width, height): (u32, u32),
    rgb: &[u8],
) -> Result<(), FigureError> {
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
pub(crate) fn check_grid(grid: &Grid) -> Result<usize, FigureError> {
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
pub(crate) fn value_range(
    values: &[f64],
    fixed: Option<(f64, f64)>,
) -> Result<(f64, f64), FigureError> {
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
pub(crate) fn usable_span(lo: f64, hi: f64) -> bool {
    let span = hi - lo;
    lo.is_finite() && hi.is_finite() && span.is_finite() && span > 1e-9 * lo.abs().max(hi.abs())
}

/// Min and max of the finite values, `None` if there is none.
pub(crate) fn finite_min_max(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// Gives a zero-width range some width so that constant data can still be drawn.
pub(crate) fn widen_if_flat(lo: f64, hi: f64) -> (f64, f64) {
    if hi - lo > 1e-9 * lo.abs().max(hi.abs()) {
        return (lo, hi);
    }
    let pad = if lo == 0.0 { 0.5 } else { 0.05 * lo.abs() };
    (lo - pad, hi + pad)
}

/// Font sizes in pixels for a figure drawn at `scale` times the reference size.
pub(crate) struct Fonts {
    pub(crate) title: f64,
    pub(crate) label: f64,
    pub(crate) tick: f64,
    pub(crate) scale: f64,
}

impl Fonts {
    /// Sizes for an area of `dim` pixels whose reference size is `reference`.
    pub(crate) fn for_area(dim: (u32, u32), reference: (f64, f64)) -> Self {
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
    pub(crate) fn px(&self, base: f64) -> i32 {
        (base * self.scale).round().max(1.0) as i32
    }
}

/// Black text of `size` pixels in the embedded font.
pub(crate) fn text_style(size: f64) -> TextStyle<'static> {
    (FONT, size).into_font().color(&BLACK)
}

/// Width in pixels of `text` drawn in `style` on `area` (0 if it cannot be measured).
pub(crate) fn text_width<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: &str,
    style: &TextStyle,
) -> i32 {
    area.estimate_text_size(text, style)
        .map(|(w, _)| i32::try_from(w).unwrap_or(i32::MAX))
        .unwrap_or(0)
}

/// Splits a polyline into the pieces `clip` keeps of its segments; non-finite points (as
/// `finite` says) break the line.
pub(crate) fn clip_pieces<P: Copy + PartialEq>(
    points: &[P],
    finite: impl Fn(&P) -> bool,
    clip: impl Fn(P, P) -> Option<(P, P)>,
) -> Vec<Vec<P>> {
    let mut pieces = Vec::new();
    let mut current: Vec<P> = Vec::new();
    for pair in points.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        let clipped = if finite(&a) && finite(&b) {
            clip(a, b)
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

/// The parameter range `t0..=t1` within `0..=1` of a segment's points `a + t (b - a)` that meet
/// every constraint `p t <= q` (Liang-Barsky); None if the segment misses the region.
pub(crate) fn clip_range(constraints: impl IntoIterator<Item = (f64, f64)>) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in constraints {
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
    Some((t0, t1))
}

/// Writes the vector twin of the figure `png_path` (the same name with `.svg`) drawn by `draw`.
/// The text is kept as text in the file, so its font is the viewer's.
pub(crate) fn write_svg(
    png_path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<SVGBackend<'_>, Shift>) -> Result<(), FigureError>,
) -> Result<(), FigureError> {
    check_size(size)?;
    ensure_font()?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE)?;
        draw(&root)?;
        root.present()?;
    }
    let path = png_path.with_extension("svg");
    std::fs::write(&path, svg).map_err(|source| FigureError::Io { path, source })
}
