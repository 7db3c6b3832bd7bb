//! The contract's memory layout as data: every payload's size, alignment, fields (offset, size,
//! element type) and iceoryx2 type name, with the service names and codes. A process in another
//! language checks its mirrors against [`contract_json`] (the Python package does, in
//! `tests/python_contract.rs`), so a layout change here cannot pass unnoticed there.

use crate::payload::*;
use crate::{CONTRACT_VERSION, Role, Service};
use iceoryx2::prelude::ZeroCopySend;
use std::fmt::Write as _;

/// The name of a field's type as the JSON gives it: `u32`, `f64`, `f64[3]`, `u8[120]`.
pub trait FieldType {
    fn name() -> String;
}

macro_rules! scalar {
    ($($t:ty),*) => {$(
        impl FieldType for $t {
            fn name() -> String {
                stringify!($t).to_string()
            }
        }
    )*};
}
scalar!(u8, u32, u64, f64);

impl<T: FieldType, const N: usize> FieldType for [T; N] {
    fn name() -> String {
        format!("{}[{N}]", T::name())
    }
}

/// One field of a payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    pub ty: String,
}

/// One payload type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    /// The Rust name.
    pub name: &'static str,
    /// The iceoryx2 type name (`#[type_name]`), which a peer must announce to open a service.
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<Field>,
}

/// The size and type name of the field `get` reads (the closure only fixes the types).
fn field<S, F: FieldType>(_get: fn(&S) -> &F) -> (usize, String) {
    (std::mem::size_of::<F>(), F::name())
}

macro_rules! layout {
    ($t:ident { $($f:ident),* $(,)? }) => {
        Layout {
            name: stringify!($t),
            // SAFETY: reads the name given by `#[type_name]`; nothing else is assumed.
            type_name: unsafe { <$t as ZeroCopySend>::type_name() },
            size: std::mem::size_of::<$t>(),
            align: std::mem::align_of::<$t>(),
            fields: vec![$({
                let (size, ty) = field(|s: &$t| &s.$f);
                Field { name: stringify!($f), offset: std::mem::offset_of!($t, $f), size, ty }
            }),*],
        }
    };
}

/// Every payload and header of the contract, with every field in declaration order.
pub fn layouts() -> Vec<Layout> {
    vec![
        layout!(CaptureEvent {
            contract,
            _reserved,
            frame,
            plan,
            t_s,
            pose,
            capture_ns
        }),
        layout!(BatchHeader {
            contract,
            _reserved,
            frame,
            plan,
            t_s,
            pose,
            count,
            capture_ns,
            sent_ns
        }),
        layout!(WireMeasurement {
            row,
            col,
            rows,
            cols,
            value,
            variance
        }),
        layout!(FrameHeader {
            contract,
            _reserved,
            frame,
            plan,
            t_s,
            pose,
            update_s,
            cells,
            measurements,
            capture_ns,
            fused_ns,
            frames_fused,
            row,
            col,
            rows,
            cols
        }),
        layout!(ImageHeader {
            contract,
            bits,
            frame,
            t_s,
            pose,
            width,
            height,
            bands,
            _reserved,
            capture_ns,
            sent_ns
        }),
        layout!(SnapshotHeader {
            contract,
            layout,
            version,
            frames_fused,
            next_frame,
            t_s,
            rows,
            cols,
            resolution_m,
            origin_m,
            rejected_batches,
            skipped_frames,
            duplicate_batches,
            epoch,
            capture_ns,
            published_ns,
            prior_build_s,
            row,
            col,
            rect_rows,
            rect_cols
        }),
        layout!(WindowRequest {
            contract,
            _reserved,
            plan,
            frames_required,
            row,
            col,
            rows,
            cols
        }),
        layout!(WindowHeader {
            contract,
            _reserved,
            plan,
            snapshot_version,
            frames_fused,
            next_frame,
            epoch,
            row,
            col,
            rows,
            cols,
            capture_ns,
            published_ns
        }),
        layout!(PlanRequest {
            contract,
            _reserved,
            plan,
            t_s,
            start,
            frames_required,
            remaining_budget_s
        }),
        layout!(PlanHeader {
            contract,
            last,
            plan,
            waypoints,
            lattice_waypoints,
            segments,
            coeffs,
            derivative,
            snapshot_version,
            snapshot_newest,
            evaluations,
            lattice_evaluations,
            objective,
            lattice_objective,
            gain,
            precompute_s,
            lattice_s,
            optimise_s,
            planning_s,
            snapshot_capture_ns,
            published_ns,
            note
        }),
        layout!(AckEvent {
            contract,
            kind,
            frame,
            next_frame,
            epoch
        }),
        layout!(TrackingSample {
            contract,
            _reserved,
            sample,
            plan,
            t_s,
            planned,
            reported
        }),
        layout!(ExecutorReport {
            contract,
            kind,
            ended,
            _reserved,
            t_s,
            origin_unix_ns,
            tracking_samples,
            setpoints_sent,
            heartbeats,
            frames_received,
            garbage_bytes,
            crc_errors,
            unknown_messages,
            malformed,
            non_finite,
            foreign,
            link_losses,
            pilot_takeovers,
            camera_triggers
        }),
        layout!(StatusEvent {
            contract,
            kind,
            plan,
            frames,
            t_s,
            value,
            role,
            _reserved,
            incarnation
        }),
    ]
}

/// `(group, [(NAME, group::NAME), ...])`.
macro_rules! group {
    ($m:ident: $($c:ident),* $(,)?) => {
        (stringify!($m), vec![$((stringify!($c), $m::$c)),*])
    };
}

/// The named codes of the contract, grouped as in the Rust modules.
pub fn codes() -> Vec<(&'static str, Vec<(&'static str, u32)>)> {
    let roles = Role::ALL.iter().map(|r| (r.name(), r.code())).collect();
    vec![
        group!(ack: FUSED, REFUSED, DUPLICATE, STATE),
        group!(status: PLAN_FLOWN, DONE, HOVER, STARTED, FINISHED, PLAN_SLOWED, PLAN_REFUSED,
            PAUSED, RESUMED, RECORDED, MAP_WANTED),
        group!(ending: BUDGET, PILOT, LINK_LOST, INTERRUPTED),
        group!(executor_kind: SIM, MAVLINK, IMAGES),
        group!(snapshot_layout: DENSE, TILED),
        ("role", roles),
    ]
}

/// The whole contract as one JSON object: `version`, `constants`, `services` (leaf to full
/// name), `codes` (group to name to value), `slice_element` (the iceoryx2 type name of an
/// `[f64]` payload's element) and `types` (name to layout).
pub fn contract_json() -> String {
    let mut s = String::new();
    let _ = write!(s, "{{\n  \"version\": {CONTRACT_VERSION},\n");
    let _ = writeln!(
        s,
        "  \"constants\": {{\"NOTE_BYTES\": {NOTE_BYTES}, \"MEASUREMENT_F64S\": {MEASUREMENT_F64S}, \"KEYFRAME_EVERY\": {KEYFRAME_EVERY}}},"
    );
    // SAFETY: reads the primitive's built-in name.
    let f64_name = unsafe { <f64 as ZeroCopySend>::type_name() };
    let _ = writeln!(s, "  \"slice_element\": \"{f64_name}\",");
    let services: Vec<String> = Service::ALL
        .iter()
        .map(|v| format!("\"{}\": \"{}\"", v.leaf(), v.name()))
        .collect();
    let _ = writeln!(s, "  \"services\": {{{}}},", services.join(", "));
    let groups: Vec<String> = codes()
        .into_iter()
        .map(|(group, values)| {
            let values: Vec<String> = values
                .into_iter()
                .map(|(k, v)| format!("\"{k}\": {v}"))
                .collect();
            format!("    \"{group}\": {{{}}}", values.join(", "))
        })
        .collect();
    let _ = write!(s, "  \"codes\": {{\n{}\n  }},\n", groups.join(",\n"));
    let types: Vec<String> = layouts()
        .into_iter()
        .map(|l| {
            let fields: Vec<String> = l
                .fields
                .iter()
                .map(|f| {
                    format!(
                        "      {{\"name\": \"{}\", \"offset\": {}, \"size\": {}, \"type\": \"{}\"}}",
                        f.name, f.offset, f.size, f.ty
                    )
                })
                .collect();
            format!(
                "    \"{}\": {{\"type_name\": \"{}\", \"size\": {}, \"align\": {}, \"fields\": [\n{}\n    ]}}",
                l.name,
                l.type_name,
                l.size,
                l.align,
                fields.join(",\n")
            )
        })
        .collect();
    let _ = write!(s, "  \"types\": {{\n{}\n  }}\n}}\n", types.join(",\n"));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A field missing from [`layouts`] leaves a gap or a short tail: the listed fields must
    /// tile each type exactly (the payloads have no padding).
    #[test]
    fn the_listed_fields_tile_every_type() {
        for l in layouts() {
            let mut end = 0;
            for f in &l.fields {
                assert_eq!(f.offset, end, "{}.{} after a gap", l.name, f.name);
                end = f.offset + f.size;
            }
            assert_eq!(end, l.size, "{}: fields end before the type", l.name);
            assert!(l.type_name.starts_with("terrain_ipp::"), "{}", l.type_name);
        }
    }

    #[test]
    fn the_json_names_every_type_and_service() {
        let j = contract_json();
        for l in layouts() {
            assert!(j.contains(&format!("\"{}\"", l.type_name)), "{}", l.name);
        }
        for s in Service::ALL {
            assert!(j.contains(&format!("\"{}\"", s.name())), "{s:?}");
        }
        assert!(j.contains("\"slice_element\": \"f64\""), "{j}");
    }
}
