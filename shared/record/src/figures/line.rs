//! Line plots against mission time.

use super::*;

/// A curve ready to draw: pieces of polyline inside the axes, the band polygon (if any), style.
pub(crate) struct PreparedSeries {
    pub(crate) label: String,
    pub(crate) colour: RGBColor,
    pub(crate) dashed: bool,
    pub(crate) pieces: Vec<Vec<(f64, f64)>>,
    pub(crate) band: Vec<(f64, f64)>,
}

/// Draws one line plot filling `area`.
pub(crate) fn draw_line_plot<DB: DrawingBackend>(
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
pub(crate) struct LineLayout {
    pub(crate) margin: i32,
    pub(crate) x_axis_h: i32,
    pub(crate) y_axis_w: i32,
}

/// Builds the chart with y coordinate `y` (linear or log) and draws axes, bands, curves, legend.
pub(crate) fn plot_curves<DB, Y>(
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
pub(crate) fn format_log_tick(v: f64) -> String {
    if !(v.is_finite() && v > 0.0) {
        return String::new();
    }
    compact(v)
}

/// Splits a polyline into the pieces that lie inside `(x_min, x_max, y_min, y_max)`; non-finite
/// points break the line.
pub(crate) fn clip_polyline(
    points: &[(f64, f64)],
    bounds: (f64, f64, f64, f64),
) -> Vec<Vec<(f64, f64)>> {
    let finite = |p: &(f64, f64)| p.0.is_finite() && p.1.is_finite();
    clip_pieces(points, finite, |a, b| clip_segment(a, b, bounds))
}

/// The part of segment `a`-`b` inside the rectangle (Liang-Barsky), if any.
pub(crate) fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    (x_min, x_max, y_min, y_max): (f64, f64, f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let constraints = [
        (-dx, a.0 - x_min),
        (dx, x_max - a.0),
        (-dy, a.1 - y_min),
        (dy, y_max - a.1),
    ];
    let (t0, t1) = clip_range(constraints)?;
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
