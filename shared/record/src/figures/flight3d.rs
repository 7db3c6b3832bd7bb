//! 3-D views of a flight over a map.

use super::*;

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
/// [`Flight3dSpec`]), and its SVG twin. `values` holds one value per grid cell in grid index
/// order.
pub fn flight_3d_png(
    path: &Path,
    grid: &Grid,
    values: &[f64],
    spec: &Flight3dSpec,
) -> Result<(), FigureError> {
    let (rgb, _) = render_rgb(spec.size, |root| {
        draw_flight_3d(root, grid, values, spec, Paint::Pixels)
    })?;
    write_png(path, spec.size, &rgb)?;
    write_svg(path, spec.size, |root| {
        draw_flight_3d(root, grid, values, spec, Paint::Shapes)
    })
}

/// The plotters coordinate of a world point: plotters' second axis is the vertical one, and its
/// third runs towards the viewer, so north is negated to keep the view un-mirrored.
pub(crate) fn plot3(p: [f64; 3]) -> (f64, f64, f64) {
    (p[0], p[2], -p[1])
}

/// The 3-D box of a flight figure: (lo, hi) corners in world coordinates.
pub(crate) type Box3 = ([f64; 3], [f64; 3]);

/// Draws a [`Flight3dSpec`] figure filling `area`.
pub(crate) fn draw_flight_3d<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    grid: &Grid,
    values: &[f64],
    spec: &Flight3dSpec,
    paint: Paint,
) -> Result<(), FigureError> {
    let mask = layer_mask(grid, values, spec.hatch.as_ref())?;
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
    // Colour bar column on the right, as in the 2-D maps.
    let FigureBody {
        body,
        size: (_, body_h),
        plot: plot_area,
        bar_area,
        bar,
    } = FigureBody::new(
        area,
        &spec.title,
        &fonts,
        10.0,
        spec.colormap,
        (lo, hi),
        &spec.colorbar_label,
    )?;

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

    // The map on the ground.
    let cells = CellPainter::new(
        grid,
        values,
        mask.as_deref(),
        spec.colormap,
        (lo, hi),
        &fonts,
    );
    draw_ground(&chart, &cells, &bx, paint)?;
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
        draw_flown_path(chart.plotting_area(), line, &fonts)?;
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
    bar.draw(&bar_area, ((body_h - bar_h) / 2, bar_h), &fonts, paint)?;
    Ok(())
}

/// The 3-D chart type of flight figures.
pub(crate) type Chart3d<'a, DB> =
    ChartContext<'a, DB, Cartesian3d<RangedCoordf64, RangedCoordf64, RangedCoordf64>>;

/// The eight corners of a box.
pub(crate) fn box_corners((lo, hi): &Box3) -> [[f64; 3]; 8] {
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
pub(crate) fn min_max_i32(values: impl Iterator<Item = i32>) -> (i32, i32) {
    values
        .fold(None, |acc: Option<(i32, i32)>, v| match acc {
            None => Some((v, v)),
            Some((a, b)) => Some((a.min(v), b.max(v))),
        })
        .unwrap_or((0, 0))
}

/// Paints the map onto the ground plane (the bottom of the box). As pixels, every pixel of the
/// projected ground is mapped back to world x, y and coloured by the cell there; as shapes, each
/// cell (cut to the box) is one projected quadrilateral.
pub(crate) fn draw_ground<DB: DrawingBackend>(
    chart: &Chart3d<'_, DB>,
    cells: &CellPainter<'_>,
    (blo, bhi): &Box3,
    paint: Paint,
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
    let grid = cells.grid;
    let (gx0, gx1, gy0, gy1) = grid.extent();
    if paint == Paint::Shapes {
        // Hatch lines in metres, about as far apart on screen as the pixel pattern's.
        let period = f64::from(cells.hatch_period) / a.0.hypot(a.1).max(1e-9);
        let line = HATCH_LINE.mix(0.6).stroke_width(cells.hatch_width as u32);
        let res = grid.resolution_m;
        let (kr, kc) = cells.block();
        for row in (0..grid.rows).step_by(kr) {
            let row_end = (row + kr).min(grid.rows);
            let y0 = (gy0 + row as f64 * res).max(blo[1]);
            let y1 = (gy0 + row_end as f64 * res).min(bhi[1]).min(gy1);
            for col in (0..grid.cols).step_by(kc) {
                let col_end = (col + kc).min(grid.cols);
                let x0 = (gx0 + col as f64 * res).max(blo[0]);
                let x1 = (gx0 + col_end as f64 * res).min(bhi[0]).min(gx1);
                if !(x0 < x1 && y0 < y1) {
                    continue;
                }
                let (colour, hatched) = cells.block_colour(row..row_end, col..col_end);
                let corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)];
                let quad = corners.map(|(x, y)| plot3([x, y, blo[2]]));
                let area = chart.plotting_area();
                area.draw(&Polygon::new(quad.to_vec(), colour.filled()))?;
                if hatched {
                    for (p, q) in hatch_segments([(x0, y0), (x1, y1)], period, 0.0) {
                        let ends = vec![plot3([p.0, p.1, blo[2]]), plot3([q.0, q.1, blo[2]])];
                        area.draw(&PathElement::new(ends, line))?;
                    }
                }
            }
        }
        return Ok(());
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
            let colour = cells.pixel(row * grid.cols + col, (u, v));
            plot.draw_pixel((u - base_x, v - base_y), &colour)?;
        }
    }
    Ok(())
}

/// An edge of the 3-D box in plotters coordinates: (start, end).
pub(crate) type Edge3 = ([f64; 3], [f64; 3]);

/// Names the three axes next to their tick labels, on the edges plotters put the ticks on.
pub(crate) fn draw_axis_labels_3d<DB: DrawingBackend>(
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
pub(crate) fn draw_flight_legend<DB: DrawingBackend>(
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
pub(crate) fn clip_polyline_3d(points: &[[f64; 3]], bx: &Box3) -> Vec<Vec<[f64; 3]>> {
    let finite = |p: &[f64; 3]| p.iter().all(|v| v.is_finite());
    clip_pieces(points, finite, |a, b| clip_segment_3d(a, b, bx))
}

/// The part of segment `a`-`b` inside the box (Liang-Barsky in three dimensions), if any.
pub(crate) fn clip_segment_3d(
    a: [f64; 3],
    b: [f64; 3],
    (lo, hi): &Box3,
) -> Option<([f64; 3], [f64; 3])> {
    let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let constraints = (0..3).flat_map(|i| [(-d[i], a[i] - lo[i]), (d[i], hi[i] - a[i])]);
    let (t0, t1) = clip_range(constraints)?;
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
