//! The decoders: every message a process receives is checked here before it is used, and a
//! refusal names the field and the value.

use crate::{
    BatchHeader, CONTRACT_VERSION, FrameHeader, ImageHeader, MEASUREMENT_F64S, PlanHeader,
    SnapshotHeader, WindowHeader, WindowRequest, WireMeasurement, snapshot_layout,
};

/// A message that breaks the contract.
#[derive(Debug, Clone, PartialEq)]
pub enum WireError {
    Contract {
        what: &'static str,
        got: u32,
    },
    Length {
        what: &'static str,
        field: &'static str,
        header: u64,
        payload: usize,
    },
    Field {
        what: &'static str,
        field: String,
        value: String,
        reason: &'static str,
    },
    SnapshotSize {
        rows: u64,
        cols: u64,
        len: usize,
        want_rows: usize,
        want_cols: usize,
        want_len: usize,
        tiled: bool,
    },
    FrameSize {
        cells: u64,
        measurements: u64,
        len: usize,
        want_cells: usize,
        rect_cells: usize,
        want_len: usize,
    },
    PlanLength {
        waypoints: u64,
        lattice_waypoints: u64,
        segments: u64,
        coeffs: u64,
        len: usize,
    },
}

impl std::fmt::Display for WireError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Contract { what, got } => write!(
                f,
                "{what}: contract version {got}, this process speaks {CONTRACT_VERSION}"
            ),
            Self::Length {
                what,
                field,
                header,
                payload,
            } => write!(
                f,
                "{what}: header says {field} = {header} but the payload holds {payload}"
            ),
            Self::Field {
                what,
                field,
                value,
                reason,
            } => write!(f, "{what}: {field} = {value}: {reason}"),
            Self::SnapshotSize {
                rows,
                cols,
                len,
                want_rows,
                want_cols,
                want_len,
                tiled,
            } => write!(
                f,
                "snapshot: header says rows = {rows}, cols = {cols} and the payload holds {len} values; this map is {want_rows} x {want_cols} ({want_len} values: {})",
                if *tiled {
                    "the rectangle's mean, then its variances"
                } else {
                    "mean, then covariance"
                }
            ),
            Self::FrameSize {
                cells,
                measurements,
                len,
                want_cells,
                rect_cells,
                want_len,
            } => write!(
                f,
                "frame report: header says cells = {cells}, measurements = {measurements} and the payload holds {len} values; this map has {want_cells} cells, the rectangle {rect_cells} ({want_len} values: the rectangle's mean, its variances, then 6 per measurement)"
            ),
            Self::PlanLength {
                waypoints,
                lattice_waypoints,
                segments,
                coeffs,
                len,
            } => write!(
                f,
                "plan: header says waypoints = {waypoints}, lattice_waypoints = {lattice_waypoints}, segments = {segments}, coeffs = {coeffs} but the payload holds {len} values (needs segments >= 1, coeffs >= 1 and 3 waypoints + 3 lattice_waypoints + segments + 3 segments coeffs values)"
            ),
        }
    }
}

impl std::error::Error for WireError {}

/// The size of the map every process of a mission shares: what the decoders check against.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapShape {
    pub rows: usize,
    pub cols: usize,
}

impl MapShape {
    pub fn cells(&self) -> usize {
        self.rows * self.cols
    }

    /// A block of cells lies on the map: at least one cell, within the rows and columns.
    pub fn holds(&self, [row, col, rows, cols]: [u32; 4]) -> bool {
        let within = |start: u32, extent: u32, limit: usize| {
            u64::from(start) + u64::from(extent) <= limit as u64
        };
        rows > 0 && cols > 0 && within(row, rows, self.rows) && within(col, cols, self.cols)
    }
}

/// Refuses a message from another contract version.
pub fn check_contract(what: &'static str, got: u32) -> Result<(), WireError> {
    if got == CONTRACT_VERSION {
        Ok(())
    } else {
        Err(WireError::Contract { what, got })
    }
}

/// Checks a received image: contract, 8 or 16 bits, 1 to 4 bands, a size, a payload of exactly
/// `width * height * bands * bits / 8` bytes, a finite pose above the ground. Nothing else is
/// assumed of the pixels; the image's size against the camera is ingest's check.
pub fn decode_image<'a>(header: &ImageHeader, payload: &'a [u8]) -> Result<&'a [u8], WireError> {
    const WHAT: &str = "image";
    check_contract(WHAT, header.contract)?;
    let field = |name: &str, value: String, reason| WireError::Field {
        what: WHAT,
        field: name.to_string(),
        value,
        reason,
    };
    if header.bits != 8 && header.bits != 16 {
        return Err(field("bits", header.bits.to_string(), "must be 8 or 16"));
    }
    if !(1..=4).contains(&header.bands) {
        return Err(field("bands", header.bands.to_string(), "must be 1 to 4"));
    }
    for (name, v) in [("width", header.width), ("height", header.height)] {
        if v == 0 {
            return Err(field(name, "0".into(), "an image has pixels"));
        }
    }
    let want =
        header.width as u64 * header.height as u64 * header.bands as u64 * (header.bits as u64 / 8);
    if want != payload.len() as u64 {
        return Err(WireError::Length {
            what: WHAT,
            field: "width * height * bands * bits / 8",
            header: want,
            payload: payload.len(),
        });
    }
    let names = ["pose[0] (x)", "pose[1] (y)", "pose[2] (altitude)"];
    for (name, v) in names.iter().zip(&header.pose[..3]) {
        if !v.is_finite() {
            return Err(field(name, v.to_string(), "must be finite"));
        }
    }
    if header.pose[2] <= 0.0 {
        return Err(field(
            "pose[2] (altitude)",
            header.pose[2].to_string(),
            "must be above the ground",
        ));
    }
    if !header.t_s.is_finite() {
        return Err(field("t_s", header.t_s.to_string(), "must be finite"));
    }
    for (i, v) in header.pose[3..].iter().enumerate() {
        if v.is_infinite() {
            return Err(field(
                &format!("pose[{}]", i + 3),
                v.to_string(),
                "must be finite or NaN (level)",
            ));
        }
    }
    Ok(payload)
}

/// Checks a received batch against the map: header consistent, every block on the map, values
/// finite, variances finite and > 0. Nothing is accepted unless all is; then the payload is
/// handed back as it is.
pub fn decode_batch<'a>(
    header: &BatchHeader,
    payload: &'a [WireMeasurement],
    grid: &MapShape,
) -> Result<&'a [WireMeasurement], WireError> {
    const WHAT: &str = "measurement batch";
    check_contract(WHAT, header.contract)?;
    if header.count != payload.len() as u64 {
        return Err(WireError::Length {
            what: WHAT,
            field: "count",
            header: header.count,
            payload: payload.len(),
        });
    }
    let field = |name: String, value: String, reason| WireError::Field {
        what: WHAT,
        field: name,
        value,
        reason,
    };
    if !header.t_s.is_finite() {
        return Err(field("t_s".into(), header.t_s.to_string(), "not finite"));
    }
    if let Some(k) = header.pose.iter().position(|v| !v.is_finite()) {
        return Err(field(
            format!("pose[{k}]"),
            header.pose[k].to_string(),
            "not finite",
        ));
    }
    // Every block covers at least one cell: a camera frame never holds more blocks than the map
    // has cells. A larger batch is a fault (or an attack on fusion's time), not a measurement.
    if payload.len() > grid.cells() {
        return Err(field(
            "count".into(),
            payload.len().to_string(),
            "more measurements than the map has cells",
        ));
    }
    for (i, w) in payload.iter().enumerate() {
        measurement(WHAT, i, w, grid)?;
    }
    Ok(payload)
}

/// One measurement checked against the map: block on it, value finite, variance finite and > 0.
fn measurement(
    what: &'static str,
    i: usize,
    m: &WireMeasurement,
    grid: &MapShape,
) -> Result<(), WireError> {
    let field = |name: String, value: String, reason| WireError::Field {
        what,
        field: name,
        value,
        reason,
    };
    let [row, col, rows, cols] = [m.row, m.col, m.rows, m.cols];
    let (value, variance) = (m.value, m.variance);
    if !grid.holds([row, col, rows, cols]) {
        return Err(field(
            format!("measurement[{i}].block"),
            format!("rows {row}+{rows} cols {col}+{cols}"),
            "outside the map",
        ));
    }
    if !value.is_finite() {
        return Err(field(
            format!("measurement[{i}].value"),
            value.to_string(),
            "not finite",
        ));
    }
    if !(variance.is_finite() && variance > 0.0) {
        return Err(field(
            format!("measurement[{i}].variance"),
            variance.to_string(),
            "must be finite and > 0",
        ));
    }
    Ok(())
}

/// Checks a snapshot against the map it should describe; returns (mean, covariance).
pub fn decode_snapshot<'a>(
    header: &SnapshotHeader,
    payload: &'a [f64],
    grid: &MapShape,
) -> Result<(&'a [f64], &'a [f64]), WireError> {
    let n = grid.cells();
    snapshot_checks(header, payload, grid, snapshot_layout::DENSE, n + n * n)?;
    Ok(payload.split_at(n))
}

/// A tiled map's snapshot, checked: the rectangle it carries and its cells' mean and variances.
#[derive(Debug, Clone, PartialEq)]
pub struct TiledSnapshot<'a> {
    /// Row, col, rows, cols (0 x 0: nothing changed).
    pub rect: [usize; 4],
    pub mean: &'a [f64],
    pub variances: &'a [f64],
    /// The rectangle is the whole map: a key frame.
    pub whole: bool,
}

/// A tiled map's snapshot: the rectangle on the map, its mean and variances (every variance
/// finite and > 0).
pub fn decode_tiled_snapshot<'a>(
    header: &SnapshotHeader,
    payload: &'a [f64],
    grid: &MapShape,
) -> Result<TiledSnapshot<'a>, WireError> {
    const WHAT: &str = "snapshot";
    check_contract(WHAT, header.contract)?;
    let corners = [header.row, header.col, header.rect_rows, header.rect_cols];
    let rect = rect_on_map(WHAT, corners, grid)?;
    let k = rect[2] * rect[3];
    snapshot_checks(header, payload, grid, snapshot_layout::TILED, 2 * k)?;
    let (mean, variances) = payload.split_at(k);
    if let Some(i) = variances.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
        return Err(WireError::Field {
            what: WHAT,
            field: format!("variance {i} of the rectangle"),
            value: variances[i].to_string(),
            reason: "must be finite and > 0",
        });
    }
    Ok(TiledSnapshot {
        rect,
        mean,
        variances,
        whole: k == grid.cells(),
    })
}

/// A rectangle of cells (row, col, rows, cols) that lies on the map, or is 0 x 0 at (0, 0).
fn rect_on_map(
    what: &'static str,
    corners: [u64; 4],
    grid: &MapShape,
) -> Result<[usize; 4], WireError> {
    let empty = corners == [0; 4];
    let on_map =
        corners.iter().all(|&v| v <= u64::from(u32::MAX)) && grid.holds(corners.map(|v| v as u32));
    if !(empty || on_map) {
        let [row, col, rows, cols] = corners;
        return Err(WireError::Field {
            what,
            field: "row, col, rows, cols".into(),
            value: format!(
                "{row}, {col}, {rows}, {cols} (map {} x {})",
                grid.rows, grid.cols
            ),
            reason: "the rectangle must lie on the map, or be 0 x 0",
        });
    }
    Ok(corners.map(|v| v as usize))
}

fn snapshot_checks(
    header: &SnapshotHeader,
    payload: &[f64],
    grid: &MapShape,
    layout: u32,
    want_len: usize,
) -> Result<(), WireError> {
    check_contract("snapshot", header.contract)?;
    if header.layout != layout {
        let name = |l: u32| match l {
            snapshot_layout::DENSE => "dense",
            snapshot_layout::TILED => "tiled",
            _ => "unknown",
        };
        return Err(WireError::Field {
            what: "snapshot",
            field: "layout".into(),
            value: format!("{} ({})", header.layout, name(header.layout)),
            reason: if layout == snapshot_layout::DENSE {
                "this map is dense (mapping.representation), expected 0"
            } else {
                "this map is tiled (mapping.representation), expected 1"
            },
        });
    }
    if header.rows != grid.rows as u64
        || header.cols != grid.cols as u64
        || payload.len() != want_len
    {
        return Err(WireError::SnapshotSize {
            rows: header.rows,
            cols: header.cols,
            len: payload.len(),
            want_rows: grid.rows,
            want_cols: grid.cols,
            want_len,
            tiled: layout == snapshot_layout::TILED,
        });
    }
    Ok(())
}

/// A window request fits the map (at least one cell, within its rows and columns) and holds
/// at most `max_cells` cells (what the `window` service is sized for).
pub fn check_window_request(
    r: &WindowRequest,
    grid: &MapShape,
    max_cells: usize,
) -> Result<(), WireError> {
    const WHAT: &str = "window request";
    check_contract(WHAT, r.contract)?;
    window_on_map(WHAT, [r.row, r.col, r.rows, r.cols], grid)?;
    // Within the map, so the product cannot overflow.
    if r.rows * r.cols > max_cells as u64 {
        return Err(WireError::Field {
            what: WHAT,
            field: "rows x cols".into(),
            value: format!("{} x {}", r.rows, r.cols),
            reason: "more cells than the window service holds (planning.field_window_cells squared)",
        });
    }
    Ok(())
}

/// The window is a block on the map ([`MapShape::holds`]).
fn window_on_map(
    what: &'static str,
    [row, col, rows, cols]: [u64; 4],
    grid: &MapShape,
) -> Result<(), WireError> {
    let block = [row, col, rows, cols].map(|v| u32::try_from(v).ok());
    if let [Some(r), Some(c), Some(h), Some(w)] = block
        && grid.holds([r, c, h, w])
    {
        return Ok(());
    }
    Err(WireError::Field {
        what,
        field: "row, col, rows, cols".into(),
        value: format!("rows {row}+{rows} cols {col}+{cols}"),
        reason: "not a block on the map",
    })
}

/// Fusion's answer to `request`: the window's mean and covariance. The window must be the one
/// asked for, and the payload hold w + w^2 finite values.
pub fn decode_window<'a>(
    header: &WindowHeader,
    payload: &'a [f64],
    request: &WindowRequest,
    grid: &MapShape,
) -> Result<(&'a [f64], &'a [f64]), WireError> {
    const WHAT: &str = "window";
    check_contract(WHAT, header.contract)?;
    let geometry = [header.row, header.col, header.rows, header.cols];
    window_on_map(WHAT, geometry, grid)?;
    let asked = [request.row, request.col, request.rows, request.cols];
    if header.plan != request.plan || geometry != asked {
        return Err(WireError::Field {
            what: WHAT,
            field: "plan, row, col, rows, cols".into(),
            value: format!("{}, {geometry:?}", header.plan),
            reason: "not the window asked for",
        });
    }
    let w = (header.rows * header.cols) as usize;
    if payload.len() != w + w * w {
        return Err(WireError::Length {
            what: WHAT,
            field: "rows x cols (mean, then covariance)",
            header: (w + w * w) as u64,
            payload: payload.len(),
        });
    }
    if let Some(i) = payload.iter().position(|v| !v.is_finite()) {
        return Err(WireError::Field {
            what: WHAT,
            field: format!("value {i}"),
            value: payload[i].to_string(),
            reason: "must be finite",
        });
    }
    Ok(payload.split_at(w))
}

/// A frame report's payload, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameParts<'a> {
    /// The rectangle the frame changed: row, col, rows, cols (0 x 0 when nothing changed).
    pub rect: [usize; 4],
    /// Mean and variances of the rectangle's cells, row by row.
    pub mean: &'a [f64],
    pub variances: &'a [f64],
    pub measurements: Vec<WireMeasurement>,
}

/// Checks a frame report against the map: the rectangle on it, sizes, and every measurement as
/// in [`decode_batch`].
pub fn decode_frame<'a>(
    header: &FrameHeader,
    payload: &'a [f64],
    grid: &MapShape,
) -> Result<FrameParts<'a>, WireError> {
    const WHAT: &str = "frame report";
    check_contract(WHAT, header.contract)?;
    let n = grid.cells();
    if header.frames_fused == 0 {
        return Err(WireError::Field {
            what: WHAT,
            field: "frames_fused".into(),
            value: "0".into(),
            reason: "a fused frame counts itself: at least 1",
        });
    }
    let rect = rect_on_map(
        WHAT,
        [header.row, header.col, header.rows, header.cols],
        grid,
    )?;
    // On the map, so the product is at most n.
    let k = rect[2] * rect[3];
    let want = (header.measurements as usize)
        .checked_mul(MEASUREMENT_F64S)
        .and_then(|m| m.checked_add(2 * k));
    if header.cells != n as u64 || want != Some(payload.len()) {
        return Err(WireError::FrameSize {
            cells: header.cells,
            measurements: header.measurements,
            len: payload.len(),
            want_cells: n,
            rect_cells: k,
            want_len: want.unwrap_or(usize::MAX),
        });
    }
    let (mean, rest) = payload.split_at(k);
    let (variances, wire) = rest.split_at(k);
    let measurements = wire
        .chunks_exact(MEASUREMENT_F64S)
        .enumerate()
        .map(|(i, m)| {
            let mut coords = [0u32; 4];
            for (k, (c, name)) in coords
                .iter_mut()
                .zip(["row", "col", "rows", "cols"])
                .enumerate()
            {
                let v = m[k];
                if !(v.fract() == 0.0 && (0.0..=f64::from(u32::MAX)).contains(&v)) {
                    return Err(WireError::Field {
                        what: WHAT,
                        field: format!("measurement[{i}].{name}"),
                        value: v.to_string(),
                        reason: "not a cell index",
                    });
                }
                *c = v as u32;
            }
            let [row, col, rows, cols] = coords;
            let w = WireMeasurement {
                row,
                col,
                rows,
                cols,
                value: m[4],
                variance: m[5],
            };
            measurement(WHAT, i, &w, grid).map(|()| w)
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(FrameParts {
        rect,
        mean,
        variances,
        measurements,
    })
}

/// The inverse of [`measurement_f64s`], for values this project wrote itself (a journal, an
/// outbox); values from the wire go through [`decode_frame`], which checks them.
pub fn measurement_from_f64s(m: &[f64; MEASUREMENT_F64S]) -> WireMeasurement {
    WireMeasurement {
        row: m[0] as u32,
        col: m[1] as u32,
        rows: m[2] as u32,
        cols: m[3] as u32,
        value: m[4],
        variance: m[5],
    }
}

/// A measurement as the [`MEASUREMENT_F64S`] values of a frame report.
pub fn measurement_f64s(m: &WireMeasurement) -> [f64; MEASUREMENT_F64S] {
    [
        f64::from(m.row),
        f64::from(m.col),
        f64::from(m.rows),
        f64::from(m.cols),
        m.value,
        m.variance,
    ]
}

/// A plan's payload split into its parts.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanParts {
    pub waypoints: Vec<[f64; 3]>,
    pub lattice_waypoints: Vec<[f64; 3]>,
    pub durations_s: Vec<f64>,
    pub coefficients: Vec<f64>,
}

pub fn decode_plan(header: &PlanHeader, payload: &[f64]) -> Result<PlanParts, WireError> {
    const WHAT: &str = "plan";
    check_contract(WHAT, header.contract)?;
    if header.segments == 0
        || header.coeffs == 0
        || header.checked_payload_len() != Some(payload.len())
    {
        return Err(WireError::PlanLength {
            waypoints: header.waypoints,
            lattice_waypoints: header.lattice_waypoints,
            segments: header.segments,
            coeffs: header.coeffs,
            len: payload.len(),
        });
    }
    if let Some(i) = payload.iter().position(|v| !v.is_finite()) {
        return Err(WireError::Field {
            what: WHAT,
            field: format!("payload[{i}]"),
            value: payload[i].to_string(),
            reason: "not finite",
        });
    }
    let points = |s: &[f64]| s.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let w = 3 * header.waypoints as usize;
    let l = 3 * header.lattice_waypoints as usize;
    let s = header.segments as usize;
    Ok(PlanParts {
        waypoints: points(&payload[..w]),
        lattice_waypoints: points(&payload[w..w + l]),
        durations_s: payload[w + l..w + l + s].to_vec(),
        coefficients: payload[w + l + s..].to_vec(),
    })
}

/// Encodes plan parts in payload order.
pub fn encode_plan(parts: &PlanParts) -> Vec<f64> {
    let mut out = Vec::new();
    out.extend(parts.waypoints.iter().flatten());
    out.extend(parts.lattice_waypoints.iter().flatten());
    out.extend(&parts.durations_s);
    out.extend(&parts.coefficients);
    out
}
