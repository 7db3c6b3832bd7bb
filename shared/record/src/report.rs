//! Figures of a run directory: ground truth, map mean and map variance with the captures, and
//! for simulated missions the flown path in 3-D, the altitude profile, the metric curves and the
//! map's evolution (the paper's Fig. 5 and Fig. 6); with tracking samples, the tracking.

use crate::executor::tracking_error;
use crate::figures::{
    Colormap, FigureError, Flight3dSpec, Hatch, Legend, LinePlotSpec, MapSpec, Panel, Series,
    flight_3d_png, line_plot_png, map_png, panels_png,
};
use crate::outcome::MissionOutcome;
use crate::rundir::{RunDir, RunLog};
use terrain_config::Config;
use terrain_mapping::Grid;
use terrain_mapping::metrics::MapMetrics;
use terrain_msgs::TrackingSample;

/// Writes `ground_truth.png`, `map_mean.png` and `map_variance.png` (capture positions marked,
/// cells below mu_th hatched on the mean).
pub fn map_figures(
    run: &RunDir,
    config: &Config,
    grid: &Grid,
    truth: &[f64],
    (mean, variances): (&[f64], &[f64]),
    log: &RunLog,
) -> Result<(), FigureError> {
    let captures: Vec<(f64, f64)> = log.captures.iter().map(|c| (c.1, c.2)).collect();
    let threshold = config.metrics.interesting_threshold;
    let biomass = |title: &str| MapSpec {
        title: title.to_string(),
        colorbar_label: "value".into(),
        colormap: Colormap::BrownGreen,
        range: Some((0.0, 1.0)),
        ..MapSpec::default()
    };
    map_png(
        &run.file("ground_truth.png"),
        grid,
        truth,
        &biomass("Ground truth"),
    )?;
    map_png(
        &run.file("map_mean.png"),
        grid,
        mean,
        &MapSpec {
            points: captures.clone(),
            hatch: Some(Hatch {
                threshold,
                values: None,
            }),
            ..biomass(&format!(
                "Map mean after {} captures (hatched: < {threshold})",
                log.captures.len()
            ))
        },
    )?;
    map_png(
        &run.file("map_variance.png"),
        grid,
        variances,
        &MapSpec {
            title: format!("Map variance, Tr(P) = {:.2}", variances.iter().sum::<f64>()),
            colorbar_label: "variance".into(),
            colormap: Colormap::Viridis,
            points: captures,
            ..MapSpec::default()
        },
    )?;
    Ok(())
}

/// Writes the figures of a simulated mission into the run directory:
///
/// - `path_3d.png`: the flown path in 3-D over the final map mean (on the ground plane), with the
///   capture sites and the final position, inside the flight bounds;
/// - `altitude.png`: altitude against mission time with the captures marked;
/// - `metrics.png`: Tr(P) (log scale, with the trace over the interesting cells dashed), RMSE,
///   WRMSE and MLL against mission time as zero-order-hold steps;
/// - `map_evolution.png`: the map mean (top, hatched below mu_th, path and captures so far) and
///   variance (bottom, one colour range) after the first and the middle capture and at the end,
///   with the ground truth in a fourth column.
///
/// Degenerate missions still get figures where there is something to draw: with one or two
/// captures the first and middle columns of the map evolution coincide and are drawn once;
/// without captures the metric curves show the prior (a dot if the mission did not last) and the
/// map evolution shows the final map (the prior) alone; without any flown path or capture
/// `altitude.png` is not written, and `path_3d.png` shows the map alone.
pub fn mission_figures(
    run: &RunDir,
    config: &Config,
    outcome: &MissionOutcome,
) -> Result<(), FigureError> {
    let t_end = mission_end(outcome);
    path_3d(run, config, outcome, t_end)?;
    altitude(run, config, outcome)?;
    metrics_figure(run, config, outcome, t_end)?;
    map_evolution(run, config, outcome, t_end)?;
    Ok(())
}

/// `tracking.png`: the planned and the reported path seen from above (left), and the distance
/// between them against mission time (right). Samples with a non-finite position are gaps.
pub fn tracking_figure(run: &RunDir, samples: &[TrackingSample]) -> Result<(), FigureError> {
    let xy = |pick: fn(&TrackingSample) -> [f64; 3]| -> Vec<(f64, f64)> {
        samples
            .iter()
            .map(|s| {
                let p = pick(s);
                (p[0], p[1])
            })
            .collect()
    };
    let paths = [
        Series::new("planned (setpoints)", 0, xy(|s| s.planned)),
        Series::new("reported by the vehicle", 1, xy(|s| s.reported)),
    ];
    let path_spec = LinePlotSpec {
        title: "Tracking: planned and reported path".into(),
        x_label: "x [m]".into(),
        y_label: "y [m]".into(),
        legend: Legend::UpperRight,
        ..LinePlotSpec::default()
    };
    let errors = [Series::new(
        "error",
        3,
        samples.iter().map(|s| (s.t_s, tracking_error(s))).collect(),
    )];
    let worst = errors[0]
        .points
        .iter()
        .map(|p| p.1)
        .filter(|e| e.is_finite())
        .fold(0.0, f64::max);
    let error_spec = LinePlotSpec {
        title: format!("Tracking error (max {worst:.2} m)"),
        y_label: "distance setpoint to reported [m]".into(),
        legend: Legend::Hidden,
        // A single sample would be invisible as a line.
        points: if samples.len() < 2 {
            errors[0].points.clone()
        } else {
            Vec::new()
        },
        ..LinePlotSpec::default()
    };
    let panels = [
        Panel::Line {
            spec: &path_spec,
            series: &paths,
        },
        Panel::Line {
            spec: &error_spec,
            series: &errors,
        },
    ];
    panels_png(&run.file("tracking.png"), 2, (720, 560), &panels)
}

/// When the mission ended: the reported mission time, or later if the path or captures go on.
fn mission_end(o: &MissionOutcome) -> f64 {
    let last_path = o.trajectory.last().map_or(0.0, |s| s.0);
    let last_capture = o.log.captures.last().map_or(0.0, |c| c.0);
    [o.mission_time_s, last_path, last_capture]
        .into_iter()
        .filter(|t| t.is_finite())
        .fold(0.0, f64::max)
}

/// The time axis of the mission figures: 0 to the budget (or to the end, if it ran over).
fn time_axis(config: &Config, t_end: f64) -> Option<(f64, f64)> {
    let hi = config.flight.budget_s.max(t_end);
    (hi.is_finite() && hi > 0.0).then_some((0.0, hi))
}

/// The horizontal box of the 3-D view: the flight bounds, widened to the map if it is larger.
fn horizontal_bounds(config: &Config, grid: &Grid) -> (f64, f64, f64, f64) {
    let f = &config.flight;
    if grid.cells() == 0 {
        return (f.x_min_m, f.x_max_m, f.y_min_m, f.y_max_m);
    }
    let (x0, x1, y0, y1) = grid.extent();
    (
        f.x_min_m.min(x0),
        f.x_max_m.max(x1),
        f.y_min_m.min(y0),
        f.y_max_m.max(y1),
    )
}

/// `path_3d.png`: the flown path and capture sites above the final map mean.
fn path_3d(
    run: &RunDir,
    config: &Config,
    o: &MissionOutcome,
    t_end: f64,
) -> Result<(), FigureError> {
    let f = &config.flight;
    let path: Vec<[f64; 3]> = o.trajectory.iter().map(|s| s.1).collect();
    let spec = Flight3dSpec {
        title: format!(
            "{} mission: flown path over the final map mean (t = {t_end:.1} s)",
            o.planner.name()
        ),
        legend: [
            "flown path (grey: its shadow)".into(),
            format!("captures ({})", o.log.captures.len()),
            "final position".into(),
        ],
        colorbar_label: "map mean".into(),
        colormap: Colormap::BrownGreen,
        range: Some((0.0, 1.0)),
        bounds: Some(horizontal_bounds(config, &o.map.grid())),
        z_range: Some((f.altitude_min_m.min(0.0), f.altitude_max_m)),
        points: o.log.captures.iter().map(|c| [c.1, c.2, c.3]).collect(),
        position: path.last().copied(),
        path,
        ..Flight3dSpec::default()
    };
    flight_3d_png(&run.file("path_3d.png"), &o.map.grid(), o.map.mean(), &spec)
}

/// `altitude.png`: altitude against mission time, captures marked. Not written when there is
/// neither a flown path nor a capture.
fn altitude(run: &RunDir, config: &Config, o: &MissionOutcome) -> Result<(), FigureError> {
    let f = &config.flight;
    let curve: Vec<(f64, f64)> = o.trajectory.iter().map(|s| (s.0, s.1[2])).collect();
    let captures: Vec<(f64, f64)> = o.log.captures.iter().map(|c| (c.0, c.3)).collect();
    if curve.is_empty() && captures.is_empty() {
        return Ok(());
    }
    let y_range = (f.altitude_min_m, f.altitude_max_m);
    let spec = LinePlotSpec {
        title: format!("Altitude ({} mission)", o.planner.name()),
        y_label: "altitude [m]".into(),
        x_range: time_axis(config, mission_end(o)),
        y_range: (y_range.0 < y_range.1).then_some(y_range),
        legend: Legend::UpperRight,
        points: captures,
        points_label: "captures".into(),
        ..LinePlotSpec::default()
    };
    let series = if curve.is_empty() {
        Vec::new()
    } else {
        vec![Series::new("flown path", 0, curve)]
    };
    line_plot_png(&run.file("altitude.png"), &spec, &series)
}

/// A zero-order-hold (step) curve through time-ordered samples, held to `t_end`.
fn steps(samples: &[(f64, f64)], t_end: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(2 * samples.len() + 1);
    for (i, &(t, v)) in samples.iter().enumerate() {
        out.push((t, v));
        match samples.get(i + 1) {
            Some(&(next, _)) => out.push((next, v)),
            None if t_end > t => out.push((t_end, v)),
            None => {}
        }
    }
    out
}

/// `metrics.png`: the four metric curves of the paper's Fig. 5, one panel each.
fn metrics_figure(
    run: &RunDir,
    config: &Config,
    o: &MissionOutcome,
    t_end: f64,
) -> Result<(), FigureError> {
    let captures = &o.log.metrics;
    let prior = (0.0, o.prior_metrics);
    // The prior is the map until the first capture; Tr(P) starts there unless a capture at
    // t = 0 already gives its first value. Without captures every curve is the prior.
    let starts_at_zero = captures.first().is_some_and(|(t, _)| t.abs() < 1e-9);
    let with_prior: Vec<(f64, MapMetrics)> = std::iter::once(prior)
        .filter(|_| !starts_at_zero)
        .chain(captures.iter().copied())
        .collect();
    let others: &[(f64, MapMetrics)] = if captures.is_empty() {
        std::slice::from_ref(&prior)
    } else {
        captures
    };
    let curve = |samples: &[(f64, MapMetrics)], pick: fn(&MapMetrics) -> f64| {
        let s: Vec<(f64, f64)> = samples.iter().map(|(t, m)| (*t, pick(m))).collect();
        steps(&s, t_end)
    };
    let x_range = time_axis(config, t_end);
    // A curve of a single point (a mission that ended where it began) would be invisible as a
    // line, so it is also marked with a dot.
    let panel_spec = |title: &str, y_label: &str, log_y: bool, curve: &[(f64, f64)]| LinePlotSpec {
        title: title.into(),
        y_label: y_label.into(),
        log_y,
        x_range,
        legend: Legend::Hidden,
        points: if curve.len() < 2 {
            curve.to_vec()
        } else {
            Vec::new()
        },
        ..LinePlotSpec::default()
    };
    let all = curve(&with_prior, |m| m.trace);
    let trace_spec = LinePlotSpec {
        legend: Legend::UpperRight,
        ..panel_spec("Map uncertainty (log scale)", "Tr(P)", true, &all)
    };
    let mut trace = vec![Series::new("all cells", 0, all)];
    let interesting = curve(&with_prior, |m| m.trace_interesting);
    if interesting.iter().any(|p| p.1 > 0.0 && p.1.is_finite()) {
        trace.push(
            Series::new(
                format!(
                    "cells with mean >= {}",
                    config.metrics.interesting_threshold
                ),
                1,
                interesting,
            )
            .dashed(),
        );
    }
    let rmse = [Series::new("RMSE", 0, curve(others, |m| m.rmse))];
    let rmse_spec = panel_spec("Map error", "RMSE", false, &rmse[0].points);
    let wrmse = [Series::new("WRMSE", 0, curve(others, |m| m.wrmse))];
    let wrmse_spec = panel_spec(
        "Map error, weighted to interesting cells",
        "WRMSE",
        false,
        &wrmse[0].points,
    );
    let mll = [Series::new("MLL", 0, curve(others, |m| m.mll))];
    let mll_spec = panel_spec("Mean log loss", "MLL", false, &mll[0].points);
    let panels = [
        Panel::Line {
            spec: &trace_spec,
            series: &trace,
        },
        Panel::Line {
            spec: &rmse_spec,
            series: &rmse,
        },
        Panel::Line {
            spec: &wrmse_spec,
            series: &wrmse,
        },
        Panel::Line {
            spec: &mll_spec,
            series: &mll,
        },
    ];
    panels_png(&run.file("metrics.png"), 2, (720, 440), &panels)
}

/// One column of the map-evolution figure.
struct Snapshot<'a> {
    title: String,
    mean: &'a [f64],
    variances: std::borrow::Cow<'a, [f64]>,
    /// Flown path up to the snapshot, (x, y).
    path: Vec<(f64, f64)>,
    /// Capture positions up to the snapshot, (x, y).
    captures: Vec<(f64, f64)>,
}

/// The flown path up to time `t`, ending exactly at `last` if given (the UAV's position then).
fn path_until(o: &MissionOutcome, t: f64, last: Option<(f64, f64)>) -> Vec<(f64, f64)> {
    let mut path: Vec<(f64, f64)> = o
        .trajectory
        .iter()
        .take_while(|s| s.0 <= t + 1e-9)
        .map(|s| (s.1[0], s.1[1]))
        .collect();
    if let Some(p) = last {
        path.push(p);
    }
    path
}

/// `map_evolution.png`: as the paper's Fig. 6, the map after the first capture, after the middle
/// one and at the end (mean above, variance below), and the ground truth.
fn map_evolution(
    run: &RunDir,
    config: &Config,
    o: &MissionOutcome,
    t_end: f64,
) -> Result<(), FigureError> {
    let threshold = config.metrics.interesting_threshold;
    let captures_until = |t: f64| -> Vec<(f64, f64)> {
        o.log
            .captures
            .iter()
            .filter(|c| c.0 <= t + 1e-9)
            .map(|c| (c.1, c.2))
            .collect()
    };
    let mut columns: Vec<Snapshot<'_>> = Vec::new();
    let n = o.log.captures.len();
    // The first and the middle capture, then the end.
    for kept in &o.frames {
        let frame = &kept.map;
        let here = o.log.captures.get(kept.capture).map(|c| (c.1, c.2));
        let which = kept.which;
        columns.push(Snapshot {
            title: format!("t = {:.1} s, after the {which} capture", frame.t_s),
            mean: &frame.mean,
            variances: std::borrow::Cow::Borrowed(&frame.variances),
            path: path_until(o, frame.t_s, here),
            captures: captures_until(frame.t_s),
        });
    }
    columns.push(Snapshot {
        title: if n == 0 {
            format!("t = {t_end:.1} s, no captures")
        } else {
            format!(
                "t = {t_end:.1} s, end ({n} capture{})",
                if n == 1 { "" } else { "s" }
            )
        },
        mean: o.map.mean(),
        variances: std::borrow::Cow::Owned(o.map.variances()),
        path: path_until(o, t_end, None),
        captures: captures_until(t_end),
    });

    // One variance colour range for all columns so they compare.
    let variance_range = columns
        .iter()
        .flat_map(|c| c.variances.iter().copied())
        .filter(|v| v.is_finite())
        .fold(None, |acc: Option<(f64, f64)>, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
        .filter(|(lo, hi)| hi > lo);
    // Each column's mean (hatched, with the path and captures so far) and variance panels.
    let (mean_specs, variance_specs): (Vec<MapSpec>, Vec<MapSpec>) = columns
        .iter()
        .map(|c| {
            let mean = MapSpec {
                title: format!("Mean, {}", c.title),
                colorbar_label: "map mean".into(),
                colormap: Colormap::BrownGreen,
                range: Some((0.0, 1.0)),
                points: c.captures.clone(),
                path: c.path.clone(),
                hatch: Some(Hatch {
                    threshold,
                    values: None,
                }),
                ..MapSpec::default()
            };
            let variance = MapSpec {
                title: format!("Variance, {}", c.title),
                colorbar_label: "variance".into(),
                colormap: Colormap::Viridis,
                range: variance_range,
                ..MapSpec::default()
            };
            (mean, variance)
        })
        .unzip();
    let truth_spec = MapSpec {
        title: format!("Ground truth (hatched: < {threshold})"),
        colorbar_label: "value".into(),
        colormap: Colormap::BrownGreen,
        range: Some((0.0, 1.0)),
        hatch: Some(Hatch {
            threshold,
            values: None,
        }),
        ..MapSpec::default()
    };
    let grid = &o.map.grid();
    let mut panels: Vec<Panel<'_>> = columns
        .iter()
        .zip(&mean_specs)
        .map(|(c, spec)| Panel::Map {
            grid,
            values: c.mean,
            spec,
        })
        .collect();
    panels.push(Panel::Map {
        grid,
        values: &o.truth.values,
        spec: &truth_spec,
    });
    panels.extend(
        columns
            .iter()
            .zip(&variance_specs)
            .map(|(c, spec)| Panel::Map {
                grid,
                values: &c.variances,
                spec,
            }),
    );
    panels.push(Panel::Blank);
    panels_png(
        &run.file("map_evolution.png"),
        columns.len() + 1,
        (560, 480),
        &panels,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_hold_each_value_until_the_next_sample() {
        let s = steps(&[(0.0, 3.0), (2.0, 1.0)], 5.0);
        assert_eq!(s, vec![(0.0, 3.0), (2.0, 3.0), (2.0, 1.0), (5.0, 1.0)]);
        assert_eq!(steps(&[(5.0, 1.0)], 5.0), vec![(5.0, 1.0)]);
        assert!(steps(&[], 1.0).is_empty());
    }
}
