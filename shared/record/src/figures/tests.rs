//! Tests of the figures.

use super::*;
use crate::testing::{Image, TempDir, decode};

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
    let (rgb, rect) = render_rgb(spec.size, |root| {
        draw_map(root, &grid, &by_row, &spec, Paint::Pixels)
    })
    .unwrap();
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
    let (rgb, rect) = render_rgb(spec.size, |root| {
        draw_map(root, &grid, &by_col, &spec, Paint::Pixels)
    })
    .unwrap();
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
    let (a, rect) = render_rgb(plain.size, |r| {
        draw_map(r, &grid, &values, &plain, Paint::Pixels)
    })
    .unwrap();
    let (b, _) = render_rgb(hatched.size, |r| {
        draw_map(r, &grid, &values, &hatched, Paint::Pixels)
    })
    .unwrap();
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
        // The vector twin: the same size, the title as text, one polyline per curve at least.
        let svg = std::fs::read_to_string(path.with_extension("svg")).unwrap();
        assert!(svg.contains("width=\"900\"") && svg.contains("height=\"500\""));
        let first_text = svg.find("<text").map(|i| &svg[i..(i + 300).min(svg.len())]);
        assert!(
            svg.contains("Uncertainty"),
            "title missing from the SVG: {first_text:?}"
        );
        assert!(svg.matches("<polyline").count() >= series.len());
    }
}

/// The SVG twin of `png`: checked to be one whole `<svg>` element, and returned.
fn read_svg(png: &Path) -> String {
    let svg = std::fs::read_to_string(png.with_extension("svg")).unwrap();
    let body = svg.trim();
    assert!(
        body.starts_with("<svg"),
        "{} starts {:?}",
        png.display(),
        &body[..20]
    );
    assert!(body.ends_with("</svg>"), "{} is cut short", png.display());
    svg
}

/// How many times `<tag` opens an element with a fill colour (not `fill="none"`) in `svg`.
fn filled(svg: &str, tag: &str) -> usize {
    svg.split(&format!("<{tag} "))
        .skip(1)
        .filter(|e| !e[..e.find('>').unwrap_or(e.len())].contains("fill=\"none\""))
        .count()
}

/// Every figure has an SVG twin; heat maps paint each cell as one rectangle (or, in 3-D, one
/// polygon) and the colour bar in `BAR_STEPS` bands.
#[test]
fn every_figure_has_an_svg_twin() {
    let dir = TempDir::new("svg");
    let series = sample_series();
    let spec = LinePlotSpec::default();
    let lines = [
        Panel::Line {
            spec: &spec,
            series: &series,
        },
        Panel::Blank,
    ];
    let path = dir.file("lines.png");
    panels_png(&path, 2, (400, 300), &lines).unwrap();
    let svg = read_svg(&path);
    assert!(svg.contains("width=\"800\"") && svg.contains("<polyline"));

    // Two backgrounds (the image and the figure body), the cells and the colour bar.
    let grid = Grid::new(3, 4, 1.0, 0.0, 0.0);
    let values: Vec<f64> = (0..grid.cells()).map(|i| i as f64).collect();
    let mut map_spec = sample_map_spec(&values);
    map_spec.path.clear();
    map_spec.points.clear();
    let cells_and_bar = grid.cells() + BAR_STEPS as usize;
    let path = dir.file("map.png");
    map_png(&path, &grid, &values, &map_spec).unwrap();
    assert_eq!(filled(&read_svg(&path), "rect"), 2 + cells_and_bar);
    // Hatched cells (values below 0.4 of 0..11: cell 0) get hatch lines; the others none.
    let hatch_line = "opacity=\"0.6\" stroke=\"#282828\"";
    assert!(read_svg(&path).matches(hatch_line).count() >= 1);
    let unhatched = MapSpec {
        hatch: None,
        ..map_spec.clone()
    };
    let one = Grid::new(1, 1, 1.0, 0.0, 0.0);
    let path = dir.file("one.png");
    map_png(&path, &one, &[0.5], &unhatched).unwrap();
    assert_eq!(filled(&read_svg(&path), "rect"), 2 + 1 + BAR_STEPS as usize);
    let path = dir.file("plain.png");
    map_png(&path, &grid, &values, &unhatched).unwrap();
    assert_eq!(read_svg(&path).matches(hatch_line).count(), 0);

    let with_map = [
        Panel::Map {
            grid: &grid,
            values: &values,
            spec: &map_spec,
        },
        Panel::Map {
            grid: &grid,
            values: &values,
            spec: &map_spec,
        },
    ];
    let path = dir.file("panels.png");
    panels_png(&path, 2, (400, 300), &with_map).unwrap();
    assert_eq!(
        filled(&read_svg(&path), "rect"),
        1 + 2 * (1 + cells_and_bar)
    );

    let flight = Flight3dSpec {
        colormap: Colormap::Greens,
        ..Flight3dSpec::default()
    };
    let path = dir.file("flight.png");
    flight_3d_png(&path, &grid, &values, &flight).unwrap();
    let svg = read_svg(&path);
    assert_eq!(filled(&svg, "polygon"), grid.cells() + 3);
    assert_eq!(filled(&svg, "rect"), 2 + BAR_STEPS as usize);
}

/// The SVG of the paper's map stays a reasonable size in 2-D and 3-D.
#[test]
fn paper_map_svgs_are_small() {
    let dir = TempDir::new("svg-size");
    let grid = paper_grid();
    let values = field(&grid);
    let path = dir.file("map.png");
    map_png(&path, &grid, &values, &sample_map_spec(&values)).unwrap();
    let flight = dir.file("flight.png");
    flight_3d_png(&flight, &grid, &values, &Flight3dSpec::default()).unwrap();
    for file in [path, flight] {
        let svg = read_svg(&file);
        assert!(filled(&svg, "rect") + filled(&svg, "polygon") >= grid.cells());
        assert!(
            svg.len() < 5_000_000,
            "{}: {} bytes",
            file.display(),
            svg.len()
        );
    }
}

/// A square kilometre's map (1,333 x 1,333 cells) is drawn in the SVG as blocks of 9 x 9 cells,
/// at most 149 x 149 shapes, each the colour of its cells' mean, hatched when most of them are; its PNG
/// stays pixel by pixel.
#[test]
fn large_map_svgs_are_drawn_in_blocks() {
    let dir = TempDir::new("svg-large");
    let grid = Grid::new(1333, 1333, 0.75, -499.5, -499.5);
    // Columns alternate 0 and 1: every block's mean is near 0.5, no block is a single colour.
    let values: Vec<f64> = (0..grid.cells()).map(|i| (i % 2) as f64).collect();
    let mut spec = sample_map_spec(&values);
    spec.path.clear();
    spec.points.clear();
    spec.range = Some((0.0, 1.0));
    let path = dir.file("map.png");
    map_png(&path, &grid, &values, &spec).unwrap();
    let svg = read_svg(&path);
    // The last row and column of blocks are one cell wide: narrower than a pixel, they cover
    // no pixel's centre and are left out, as cells that small are on any map.
    let blocks = 149 * 149;
    let rects = filled(&svg, "rect") - 2 - BAR_STEPS as usize;
    assert!((148 * 148..=blocks).contains(&rects), "{rects}");
    assert!(svg.len() < 5_000_000, "{} bytes", svg.len());
    let painter = CellPainter::new(
        &grid,
        &values,
        None,
        spec.colormap,
        (0.0, 1.0),
        &Fonts::for_area((800, 700), (800.0, 700.0)),
    );
    assert_eq!(painter.block(), (9, 9));
    // Along each axis on its own: a long strip keeps its short side whole.
    let strip = Grid::new(40, 4000, 0.75, 0.0, 0.0);
    let strip_values = vec![0.5; strip.cells()];
    let fonts = Fonts::for_area((800, 700), (800.0, 700.0));
    let strip_painter = CellPainter::new(
        &strip,
        &strip_values,
        None,
        spec.colormap,
        (0.0, 1.0),
        &fonts,
    );
    assert_eq!(strip_painter.block(), (1, 25));
    let (colour, hatched) = painter.block_colour(0..9, 0..9);
    assert_eq!(colour, spec.colormap.colour(40.0 / 81.0));
    assert!(!hatched);
    // A block of one cell is that cell, hatched or not, missing or not: small maps' SVGs are
    // drawn as before.
    let small = Grid::new(2, 2, 1.0, 0.0, 0.0);
    let small_values = [0.2, f64::NAN, 0.7, 0.9];
    let mask = [true, true, false, false];
    let small_painter = CellPainter::new(
        &small,
        &small_values,
        Some(&mask),
        spec.colormap,
        (0.0, 1.0),
        &fonts,
    );
    for (i, &hatched) in mask.iter().enumerate() {
        let (r, c) = (i / 2, i % 2);
        assert_eq!(
            small_painter.block_colour(r..r + 1, c..c + 1),
            (small_painter.colour(i), hatched),
            "cell {i}"
        );
    }
    // Most of a block hatched hatches it; half does not.
    assert!(small_painter.block_colour(0..1, 0..2).1);
    assert!(!small_painter.block_colour(0..2, 0..2).1);
    let flight = dir.file("flight.png");
    flight_3d_png(&flight, &grid, &values, &Flight3dSpec::default()).unwrap();
    let svg = read_svg(&flight);
    assert!(
        filled(&svg, "polygon") <= blocks + 3,
        "{}",
        filled(&svg, "polygon")
    );
    assert!(svg.len() < 5_000_000, "{} bytes", svg.len());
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
        let _ = render_rgb(size, |r| draw_map(r, &grid, &values, &map, Paint::Pixels));
        let _ = render_rgb(size, |r| draw_line_plot(r, &line, &series));
    }
    let wide = Grid::new(2, 400, 0.5, 0.0, 0.0);
    let stripes: Vec<f64> = (0..wide.cells()).map(|i| (i % 7) as f64).collect();
    render_rgb((800, 700), |r| {
        draw_map(r, &wide, &stripes, &MapSpec::default(), Paint::Pixels)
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
    assert!(
        render_rgb((800, 700), |r| draw_map(
            r,
            &small,
            &extreme,
            &map,
            Paint::Pixels
        ))
        .is_err()
    );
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
    let lum = |c: RGBColor| 0.3 * f64::from(c.0) + 0.59 * f64::from(c.1) + 0.11 * f64::from(c.2);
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
        let _ = render_rgb((1000, 800), |r| {
            draw_flight_3d(r, &grid, &values, &odd, Paint::Pixels)
        });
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
    render_rgb((1000, 800), |r| {
        draw_flight_3d(r, &grid, &values, &gappy, Paint::Pixels)
    })
    .unwrap();
    let bare = Flight3dSpec::default();
    render_rgb((1000, 800), |r| {
        draw_flight_3d(r, &grid, &values, &bare, Paint::Pixels)
    })
    .unwrap();
    for size in [(32, 32), (64, 300), (2000, 60)] {
        let _ = render_rgb(size, |r| {
            draw_flight_3d(r, &grid, &values, &spec, Paint::Pixels)
        });
    }
    let reversed = Flight3dSpec {
        bounds: Some((5.0, -5.0, 0.0, 1.0)),
        ..Flight3dSpec::default()
    };
    assert!(matches!(
        render_rgb((1000, 800), |r| draw_flight_3d(
            r,
            &grid,
            &values,
            &reversed,
            Paint::Pixels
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
    let (rgb, _) = render_rgb(spec.size, |r| {
        draw_flight_3d(r, &grid, &by_row, &spec, Paint::Pixels)
    })
    .unwrap();
    let (north, south) = (centroid(&rgb, high), centroid(&rgb, low));
    assert!(
        north.1 + 100.0 < south.1,
        "north {north:?} should be above south {south:?}"
    );
    let by_col: Vec<f64> = (0..grid.cells())
        .map(|i| grid.row_col(i).1 as f64)
        .collect();
    let (rgb, _) = render_rgb(spec.size, |r| {
        draw_flight_3d(r, &grid, &by_col, &spec, Paint::Pixels)
    })
    .unwrap();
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
