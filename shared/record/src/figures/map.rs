//! Heat maps of one map layer and the colour bar.

use super::*;

/// Draws one map figure (title, heat map, overlays, colour bar) filling `area`; returns where the
/// heat map went, in image pixels.
pub(crate) fn draw_map<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    grid: &Grid,
    values: &[f64],
    spec: &MapSpec,
    paint: Paint,
) -> Result<PlotRect, FigureError> {
    let mask = layer_mask(grid, values, spec.hatch.as_ref())?;
    let (lo, hi) = value_range(values, spec.range)?;
    let (x_min, x_max, y_min, y_max) = grid.extent();
    let fonts = Fonts::for_area(area.dim_in_pixel(), (800.0, 700.0));
    let tick_style = text_style(fonts.tick);
    let label_style = text_style(fonts.label);

    let layout = FigureBody::new(
        area,
        &spec.title,
        &fonts,
        18.0,
        spec.colormap,
        (lo, hi),
        &spec.colorbar_label,
    )?;

    // Map plot: keep one metre equally long on both axes, push the map next to the colour bar.
    let margin = fonts.px(12.0);
    let x_axis_h = (fonts.tick * 1.2 + fonts.label * 1.4).round() as i32 + fonts.px(14.0);
    let widest_y = [y_min, y_max, 0.5 * (y_min + y_max)]
        .iter()
        .map(|&v| text_width(&layout.body, &format!("{}0", compact(v)), &tick_style))
        .max()
        .unwrap_or(0);
    let y_axis_w = widest_y + (fonts.label * 1.4).round() as i32 + fonts.px(14.0);
    let (map_w, _) = layout.plot.dim_in_pixel();
    let avail_w = map_w as i32 - y_axis_w - 2 * margin;
    let avail_h = layout.size.1 - x_axis_h - 2 * margin;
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

    let mut chart = ChartBuilder::on(&layout.plot)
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

    let plot = chart.plotting_area().strip_coord_spec();
    let (px_range, py_range) = plot.get_pixel_range();
    let (pw, ph) = (px_range.len().max(1), py_range.len().max(1));
    let cells = CellPainter::new(
        grid,
        values,
        mask.as_deref(),
        spec.colormap,
        (lo, hi),
        &fonts,
    );
    cells.draw(&plot, (pw, ph), paint)?;
    plot.draw(&Rectangle::new(
        [(0, 0), (pw as i32 - 1, ph as i32 - 1)],
        BLACK.stroke_width(1),
    ))?;

    // Overlays in world coordinates, clipped to the map.
    let bounds = (x_min, x_max, y_min, y_max);
    for piece in clip_polyline(&spec.path, bounds) {
        draw_flown_path(chart.plotting_area(), piece, &fonts)?;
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
    let (_, bar_y0) = layout.bar_area.get_base_pixel();
    let top = py_range.start - bar_y0;
    layout
        .bar
        .draw(&layout.bar_area, (top, ph as i32), &fonts, paint)?;

    Ok(PlotRect {
        x: px_range,
        y: py_range,
    })
}

/// A figure with a colour bar: the area below the title, split into the plot and the bar's column.
pub(crate) struct FigureBody<'a, DB: DrawingBackend> {
    pub(crate) body: DrawingArea<DB, Shift>,
    /// The body's size in pixels.
    pub(crate) size: (i32, i32),
    pub(crate) plot: DrawingArea<DB, Shift>,
    pub(crate) bar_area: DrawingArea<DB, Shift>,
    pub(crate) bar: ColourBar<'a>,
}

impl<'a, DB: DrawingBackend> FigureBody<'a, DB> {
    /// Clears `area`, writes the title (if any) and lays out the colour bar `gap` base pixels
    /// right of the plot.
    pub(crate) fn new(
        area: &DrawingArea<DB, Shift>,
        title: &str,
        fonts: &Fonts,
        gap: f64,
        colormap: Colormap,
        range: (f64, f64),
        label: &'a str,
    ) -> Result<Self, FigureError> {
        area.fill(&WHITE)?;
        let body = if title.is_empty() {
            area.clone()
        } else {
            area.titled(title, text_style(fonts.title))?
        };
        let (w, h) = body.dim_in_pixel();
        let size = (w as i32, h as i32);
        let bar = ColourBar::measure(&body, fonts, gap, colormap, range, label);
        let (plot, bar_area) = body.split_horizontally(size.0 - bar.column);
        Ok(Self {
            body,
            size,
            plot,
            bar_area,
            bar,
        })
    }
}

/// The colours of a map layer's cells, and how to paint them into a plot area.
pub(crate) struct CellPainter<'a> {
    pub(crate) grid: &'a Grid,
    pub(crate) values: &'a [f64],
    /// Cells to hatch, as [`layer_mask`] returns.
    pub(crate) mask: Option<&'a [bool]>,
    pub(crate) colormap: Colormap,
    pub(crate) range: (f64, f64),
    /// Hatching: a band `hatch_width` pixels wide every `hatch_period` pixels along x + y.
    pub(crate) hatch_period: i32,
    pub(crate) hatch_width: i32,
}

impl<'a> CellPainter<'a> {
    /// The painter of a layer with the hatch pattern scaled like `fonts`.
    pub(crate) fn new(
        grid: &'a Grid,
        values: &'a [f64],
        mask: Option<&'a [bool]>,
        colormap: Colormap,
        range: (f64, f64),
        fonts: &Fonts,
    ) -> Self {
        Self {
            grid,
            values,
            mask,
            colormap,
            range,
            hatch_period: fonts.px(11.0).max(5),
            hatch_width: fonts.px(1.5).max(1),
        }
    }

    /// The colour of cell `index`, lightened if it is hatched (without the hatch lines).
    pub(crate) fn colour(&self, index: usize) -> RGBColor {
        self.shade(self.values[index], self.hatched(index))
    }

    /// The colour of value `v`, lightened when hatched.
    fn shade(&self, v: f64, hatched: bool) -> RGBColor {
        let (lo, hi) = self.range;
        let colour = if v.is_finite() {
            self.colormap.colour((v - lo) / (hi - lo))
        } else {
            MISSING
        };
        if hatched {
            blend(colour, WHITE, 0.4)
        } else {
            colour
        }
    }

    /// Whether cell `index` is hatched.
    pub(crate) fn hatched(&self, index: usize) -> bool {
        self.mask.is_some_and(|m| m[index])
    }

    /// Cells per block (rows, columns) the shapes are drawn in: 1 up to [`MAX_SHAPE_BLOCKS`]
    /// cells along an axis; beyond, blocks that keep the figure to that many shapes along it (a
    /// square kilometre's 1,333 x 1,333 cells would otherwise be a 30 MB SVG of sub-pixel shapes).
    pub(crate) fn block(&self) -> (usize, usize) {
        let along = |n: usize| n.div_ceil(MAX_SHAPE_BLOCKS).max(1);
        (along(self.grid.rows), along(self.grid.cols))
    }

    /// The colour of the block of cells `rows` x `cols` (the colour of its finite values' mean)
    /// and whether it is hatched (most of its cells are). A single cell is [`Self::colour`].
    pub(crate) fn block_colour(
        &self,
        rows: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
    ) -> (RGBColor, bool) {
        let (mut sum, mut finite, mut hatched, mut all) = (0.0, 0usize, 0usize, 0usize);
        for r in rows {
            for c in cols.clone() {
                let index = r * self.grid.cols + c;
                let v = self.values[index];
                if v.is_finite() {
                    sum += v;
                    finite += 1;
                }
                hatched += usize::from(self.hatched(index));
                all += 1;
            }
        }
        // One finite value's mean is the value itself, so a single cell keeps its colour.
        let mean = if finite > 0 {
            sum / finite as f64
        } else {
            f64::NAN
        };
        let hatched = 2 * hatched > all;
        (self.shade(mean, hatched), hatched)
    }

    /// The colour of a pixel showing cell `index` at pixel (u, v), hatch lines included.
    pub(crate) fn pixel(&self, index: usize, (u, v): (i32, i32)) -> RGBColor {
        let colour = self.colour(index);
        if self.hatched(index) && (u + v).rem_euclid(self.hatch_period) < self.hatch_width {
            blend(colour, HATCH_LINE, 0.6)
        } else {
            colour
        }
    }

    /// The heat map filling `plot` (`size` pixels): pixel row 0 is the top of the plot, i.e. the
    /// highest y. `Paint::Pixels` colours one pixel at a time; `Paint::Shapes` draws one filled
    /// rectangle per cell, covering the pixels whose centres the pixel mode gives that cell, with
    /// hatch lines over hatched cells.
    pub(crate) fn draw<DB: DrawingBackend>(
        &self,
        plot: &DrawingArea<DB, Shift>,
        (pw, ph): (usize, usize),
        paint: Paint,
    ) -> Result<(), FigureError> {
        let grid = self.grid;
        let (extent_w, extent_h) = span_m(grid);
        if paint == Paint::Pixels {
            let (x_min, _, y_min, y_max) = grid.extent();
            for py in 0..ph {
                let y = y_max - (py as f64 + 0.5) / ph as f64 * extent_h;
                let row = cell_index(y - y_min, grid.resolution_m, grid.rows);
                for px in 0..pw {
                    let x = x_min + (px as f64 + 0.5) / pw as f64 * extent_w;
                    let col = cell_index(x - x_min, grid.resolution_m, grid.cols);
                    let pixel = (px as i32, py as i32);
                    plot.draw_pixel(pixel, &self.pixel(row * grid.cols + col, pixel))?;
                }
            }
            return Ok(());
        }
        // First pixel whose centre is at least `d` metres into an axis `extent` long.
        let edge = |d: f64, extent: f64, n: usize| {
            ((d / extent * n as f64 - 0.5).ceil()).clamp(0.0, n as f64) as i32
        };
        let res = grid.resolution_m;
        let line = HATCH_LINE.mix(0.6).stroke_width(self.hatch_width as u32);
        let (kr, kc) = self.block();
        for row in (0..grid.rows).step_by(kr) {
            let row_end = (row + kr).min(grid.rows);
            let top = edge(extent_h - row_end as f64 * res, extent_h, ph);
            let bottom = edge(extent_h - row as f64 * res, extent_h, ph);
            for col in (0..grid.cols).step_by(kc) {
                let col_end = (col + kc).min(grid.cols);
                let left = edge(col as f64 * res, extent_w, pw);
                let right = edge(col_end as f64 * res, extent_w, pw);
                if left >= right || top >= bottom {
                    continue;
                }
                let (colour, hatched) = self.block_colour(row..row_end, col..col_end);
                let corners = [(left, top), (right, bottom)];
                plot.draw(&Rectangle::new(corners, colour.filled()))?;
                if hatched {
                    // Centred on the pixel bands `CellPainter::pixel` darkens.
                    let band_centre = f64::from(self.hatch_width + 1) / 2.0;
                    let rect = [
                        (f64::from(left), f64::from(top)),
                        (f64::from(right), f64::from(bottom)),
                    ];
                    let period = f64::from(self.hatch_period);
                    for (a, b) in hatch_segments(rect, period, band_centre) {
                        let ends = [a, b].map(|(x, y)| (x.round() as i32, y.round() as i32));
                        plot.draw(&PathElement::new(ends.to_vec(), line))?;
                    }
                }
            }
        }
        Ok(())
    }
}

/// The hatch lines `x + y = offset + k period` (any integer k) crossing the rectangle `corners`
/// ((x0, y0), (x1, y1) with x0 <= x1 and y0 <= y1), as segments.
pub(crate) fn hatch_segments(
    [(x0, y0), (x1, y1)]: [(f64, f64); 2],
    period: f64,
    offset: f64,
) -> Vec<((f64, f64), (f64, f64))> {
    let first = ((x0 + y0 - offset) / period).ceil() * period + offset;
    (0..)
        .map(|k| first + f64::from(k) * period)
        .take_while(|&c| c <= x1 + y1)
        .filter_map(|c| {
            let (start, end) = ((c - y1).max(x0), (c - y0).min(x1));
            (start < end).then_some(((start, c - start), (end, c - end)))
        })
        .collect()
}

/// One piece of the flown path: a dark line over a white halo, in `area`'s coordinates.
pub(crate) fn draw_flown_path<DB: DrawingBackend, CT: CoordTranslate>(
    area: &DrawingArea<DB, CT>,
    piece: Vec<CT::From>,
    fonts: &Fonts,
) -> Result<(), FigureError>
where
    CT::From: Clone,
{
    let halo = PathElement::new(piece.clone(), WHITE.stroke_width(fonts.px(5.0) as u32));
    area.draw(&halo)?;
    let line = PathElement::new(piece, PATH_COLOUR.stroke_width(fonts.px(2.0) as u32));
    area.draw(&line)?;
    Ok(())
}

/// Index of the cell containing offset `d` metres from the grid edge, clamped to `0..n`.
pub(crate) fn cell_index(d: f64, resolution: f64, n: usize) -> usize {
    let i = (d / resolution).floor();
    if i <= 0.0 { 0 } else { (i as usize).min(n - 1) }
}

/// Horizontal layout of the colour bar column, in pixels from its left edge.
pub(crate) struct ColourBarGeometry {
    pub(crate) gap: i32,
    pub(crate) width: i32,
    pub(crate) tick_len: i32,
    pub(crate) text_gap: i32,
}

/// The colour bar of a map or flight figure, measured once to reserve its column and then drawn.
pub(crate) struct ColourBar<'a> {
    geometry: ColourBarGeometry,
    colormap: Colormap,
    range: (f64, f64),
    ticks: Vec<(f64, String)>,
    label: &'a str,
    /// Width of the whole column (gap, bar, ticks, tick labels, label, margin) in pixels.
    pub(crate) column: i32,
}

impl<'a> ColourBar<'a> {
    /// Lays out the bar for a figure `body`, `gap` base pixels from the plot.
    pub(crate) fn measure<DB: DrawingBackend>(
        body: &DrawingArea<DB, Shift>,
        fonts: &Fonts,
        gap: f64,
        colormap: Colormap,
        (lo, hi): (f64, f64),
        label: &'a str,
    ) -> Self {
        let tick_style = text_style(fonts.tick);
        let (values, step) = nice_ticks(lo, hi, 6);
        let ticks: Vec<(f64, String)> = values.iter().map(|&v| (v, format_tick(v, step))).collect();
        let widest_tick = ticks
            .iter()
            .map(|(_, t)| text_width(body, t, &tick_style))
            .max()
            .unwrap_or(0);
        let geometry = ColourBarGeometry {
            gap: fonts.px(gap),
            width: fonts.px(24.0),
            tick_len: fonts.px(6.0),
            text_gap: fonts.px(5.0),
        };
        let label_w = if label.is_empty() {
            0
        } else {
            (fonts.label * 1.6).round() as i32
        };
        let g = &geometry;
        let column =
            g.gap + g.width + g.tick_len + g.text_gap + widest_tick + label_w + fonts.px(10.0);
        let (body_w, _) = body.dim_in_pixel();
        Self {
            column: column.min(body_w as i32 / 2),
            geometry,
            colormap,
            range: (lo, hi),
            ticks,
            label,
        }
    }

    /// Draws the bar in `area` (its column): a vertical gradient over `(top, height)` pixels,
    /// ticks with labels on its right and the rotated label beyond them.
    pub(crate) fn draw<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        (top, height): (i32, i32),
        fonts: &Fonts,
        paint: Paint,
    ) -> Result<(), FigureError> {
        let (lo, hi) = self.range;
        let bar = &self.geometry;
        let x0 = bar.gap;
        let x1 = bar.gap + bar.width;
        let height = height.max(1);
        match paint {
            Paint::Pixels => {
                for i in 0..height {
                    let t = 1.0 - (f64::from(i) + 0.5) / f64::from(height);
                    let colour = self.colormap.colour(t);
                    for x in x0..x1 {
                        area.draw_pixel((x, top + i), &colour)?;
                    }
                }
            }
            Paint::Shapes => {
                for i in 0..BAR_STEPS {
                    let t = 1.0 - (f64::from(i) + 0.5) / f64::from(BAR_STEPS);
                    let (a, b) = (height * i / BAR_STEPS, height * (i + 1) / BAR_STEPS);
                    let corners = [(x0, top + a), (x1, top + b)];
                    area.draw(&Rectangle::new(corners, self.colormap.colour(t).filled()))?;
                }
            }
        }
        area.draw(&Rectangle::new(
            [(x0 - 1, top - 1), (x1, top + height)],
            BLACK.stroke_width(1),
        ))?;
        let tick_style = text_style(fonts.tick).pos(Pos::new(HPos::Left, VPos::Center));
        let mut right = x1 + bar.tick_len + bar.text_gap;
        let mut text_right = right;
        for (v, text) in &self.ticks {
            let y = top + ((hi - v) / (hi - lo) * f64::from(height - 1)).round() as i32;
            area.draw(&PathElement::new(
                vec![(x1, y), (x1 + bar.tick_len, y)],
                BLACK.stroke_width(1),
            ))?;
            area.draw_text(text, &tick_style, (right, y))?;
            text_right = text_right.max(right + text_width(area, text, &tick_style));
        }
        right = text_right;
        if !self.label.is_empty() {
            let style = text_style(fonts.label)
                .pos(Pos::new(HPos::Center, VPos::Center))
                .transform(FontTransform::Rotate270);
            let x = right + (fonts.label * 0.9).round() as i32;
            area.draw_text(self.label, &style, (x, top + height / 2))?;
        }
        Ok(())
    }
}

/// Checks a map layer against its grid and returns the hatch mask (cells below the threshold).
pub(crate) fn layer_mask(
    grid: &Grid,
    values: &[f64],
    hatch: Option<&Hatch>,
) -> Result<Option<Vec<bool>>, FigureError> {
    let cells = check_grid(grid)?;
    if values.len() != cells {
        return Err(FigureError::LengthMismatch {
            what: "map values vs grid cells",
            expected: cells,
            actual: values.len(),
        });
    }
    let mask = match hatch {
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
    Ok(mask)
}

/// Round-numbered ticks covering `lo..=hi`, about `target` of them, and their spacing.
pub(crate) fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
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
pub(crate) fn format_tick(v: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    if decimals > 4 || v.abs() >= 1e5 {
        return compact(v);
    }
    format!("{v:.decimals$}")
}

/// `v`, or 0 if it is a rounding error away from 0 on an axis `span` long (tick positions
/// computed as start + i * step land on -2.2e-16 instead of 0).
pub(crate) fn snap_zero(v: f64, span: f64) -> f64 {
    if v.abs() <= 1e-9 * span.abs() { 0.0 } else { v }
}

/// `v` with four significant digits, plain in 1e-3..1e5 and scientific outside.
pub(crate) fn compact(v: f64) -> String {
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

/// The map's width and height in metres.
fn span_m(grid: &Grid) -> (f64, f64) {
    let (x_min, x_max, y_min, y_max) = grid.extent();
    (x_max - x_min, y_max - y_min)
}
