"""ctypes mirrors of the pipeline's wire contract (shared/msgs in the Rust workspace).

Every payload is a ``ctypes.Structure`` with the Rust struct's fields in order, and announces the
iceoryx2 type name the Rust side gives it with ``#[type_name]``: iceoryx2 refuses to connect
ports whose type name, size or alignment disagree. ``tests/python_contract.rs`` checks every
mirror here against the layout the Rust crate prints, so a drift fails the test suite.
"""

import ctypes

CONTRACT_VERSION = 7
SERVICE_PREFIX = "terrain-ipp"
SERVICE_ROOT = f"{SERVICE_PREFIX}/v{CONTRACT_VERSION}"

# Leaves of the service names; the full name is service_name(leaf).
SERVICES = (
    "capture",
    "measurements",
    "frames",
    "snapshot",
    "plan_request",
    "plan",
    "ack",
    "status",
    "tracking",
    "executor_report",
    "images",
    "window_request",
    "window",
    "wake",
)

# Length of PlanHeader.note; f64 values per measurement in a frame report.
NOTE_BYTES = 120
MEASUREMENT_F64S = 6

# iceoryx2's name of an [f64] slice payload's element (snapshot, frames, plan).
SLICE_ELEMENT = "f64"


def service_name(leaf):
    """The full iceoryx2 service name of a contract service (``Service::name``)."""
    if leaf not in SERVICES:
        raise ValueError(f"unknown service `{leaf}`; expected one of {', '.join(SERVICES)}")
    return f"{SERVICE_ROOT}/{leaf}"


class Codes:
    """A group of named codes, readable as attributes and as a dict."""

    def __init__(self, **values):
        self.__dict__.update(values)

    def items(self):
        return dict(self.__dict__).items()


ACK = Codes(FUSED=1, REFUSED=2, DUPLICATE=3, STATE=4)
STATUS = Codes(
    PLAN_FLOWN=1,
    DONE=2,
    HOVER=3,
    STARTED=4,
    FINISHED=5,
    PLAN_SLOWED=6,
    PLAN_REFUSED=7,
    PAUSED=8,
    RESUMED=9,
    RECORDED=10,
    MAP_WANTED=11,
)
ENDING = Codes(BUDGET=0, PILOT=1, LINK_LOST=2, INTERRUPTED=3)
EXECUTOR_KIND = Codes(SIM=0, MAVLINK=1, IMAGES=2)
# SnapshotHeader.layout: mean then covariance (dense), or the mean then the variances of the
# rectangle of cells changed since the previous version (tiled; the whole map at least every
# KEYFRAME_EVERY versions).
SNAPSHOT_LAYOUT = Codes(DENSE=0, TILED=1)
KEYFRAME_EVERY = 16
ROLE = Codes(
    ingest=1, fusion=2, planner=3, executor=4, recorder=5, probe=6, launcher=7, stress=8
)

u8 = ctypes.c_uint8
u32 = ctypes.c_uint32
u64 = ctypes.c_uint64
f64 = ctypes.c_double
vec2 = f64 * 2
vec3 = f64 * 3


class Payload(ctypes.Structure):
    """Base of the mirrors: the iceoryx2 type name is ``terrain_ipp::<class name>``."""

    @classmethod
    def type_name(cls):
        return f"terrain_ipp::{cls.__name__}"

    def __repr__(self):
        fields = ", ".join(f"{name}={getattr(self, name)!r}" for name, _ in self._fields_)
        return f"{type(self).__name__}({fields})"


# The leading fields of the per-frame payloads.
_FRAME = [
    ("contract", u32),
    ("_reserved", u32),
    ("frame", u64),
    ("plan", u64),
    ("t_s", f64),
    ("pose", vec3),
]


class CaptureEvent(Payload):
    _fields_ = _FRAME + [
        ("capture_ns", u64),
    ]


class BatchHeader(Payload):
    _fields_ = _FRAME + [
        ("count", u64),
        ("capture_ns", u64),
        ("sent_ns", u64),
    ]


class WireMeasurement(Payload):
    _fields_ = [
        ("row", u32),
        ("col", u32),
        ("rows", u32),
        ("cols", u32),
        ("value", f64),
        ("variance", f64),
    ]


class FrameHeader(Payload):
    _fields_ = _FRAME + [
        ("update_s", f64),
        ("cells", u64),
        ("measurements", u64),
        ("capture_ns", u64),
        ("fused_ns", u64),
        ("frames_fused", u64),
        ("row", u64),
        ("col", u64),
        ("rows", u64),
        ("cols", u64),
    ]


class ImageHeader(Payload):
    """Header of a camera image; payload: the pixels as ``[u8]`` (row-major from the top row,
    bands interleaved, 16-bit samples little-endian)."""

    _fields_ = [
        ("contract", u32),
        ("bits", u32),
        ("frame", u64),
        ("t_s", f64),
        ("pose", f64 * 6),
        ("width", u32),
        ("height", u32),
        ("bands", u32),
        ("_reserved", u32),
        ("capture_ns", u64),
        ("sent_ns", u64),
    ]


class SnapshotHeader(Payload):
    """Header of a map snapshot; payload: mean (n) then the covariance (n x n, row-major), or on
    a tiled map (``layout`` = SNAPSHOT_LAYOUT.TILED) the mean then the variances of the cells
    ``row``, ``col``, ``rect_rows`` x ``rect_cols`` (those changed since the previous version;
    the whole map in a key frame)."""

    _fields_ = [
        ("contract", u32),
        ("layout", u32),
        ("version", u64),
        ("frames_fused", u64),
        ("next_frame", u64),
        ("t_s", f64),
        ("rows", u64),
        ("cols", u64),
        ("resolution_m", f64),
        ("origin_m", vec2),
        ("rejected_batches", u64),
        ("skipped_frames", u64),
        ("duplicate_batches", u64),
        ("epoch", u64),
        ("capture_ns", u64),
        ("published_ns", u64),
        ("prior_build_s", f64),
        ("row", u64),
        ("col", u64),
        ("rect_rows", u64),
        ("rect_cols", u64),
    ]


class WindowRequest(Payload):
    """A planner's request for the dense mean and covariance of a window of a tiled map."""

    _fields_ = [
        ("contract", u32),
        ("_reserved", u32),
        ("plan", u64),
        ("frames_required", u64),
        ("row", u64),
        ("col", u64),
        ("rows", u64),
        ("cols", u64),
    ]


class WindowHeader(Payload):
    """Fusion's window; payload: its mean (w) then covariance (w x w, row-major)."""

    _fields_ = [
        ("contract", u32),
        ("_reserved", u32),
        ("plan", u64),
        ("snapshot_version", u64),
        ("frames_fused", u64),
        ("next_frame", u64),
        ("epoch", u64),
        ("row", u64),
        ("col", u64),
        ("rows", u64),
        ("cols", u64),
        ("capture_ns", u64),
        ("published_ns", u64),
    ]


class PlanRequest(Payload):
    _fields_ = [
        ("contract", u32),
        ("_reserved", u32),
        ("plan", u64),
        ("t_s", f64),
        ("start", vec3),
        ("frames_required", u64),
        ("remaining_budget_s", f64),
    ]


class PlanHeader(Payload):
    """Header of a plan; payload: waypoints (3 w), lattice waypoints (3 l), segment durations
    (s), polynomial coefficients (s x 3 x coeffs)."""

    _fields_ = [
        ("contract", u32),
        ("last", u32),
        ("plan", u64),
        ("waypoints", u64),
        ("lattice_waypoints", u64),
        ("segments", u64),
        ("coeffs", u64),
        ("derivative", u64),
        ("snapshot_version", u64),
        ("snapshot_newest", u64),
        ("evaluations", u64),
        ("lattice_evaluations", u64),
        ("objective", f64),
        ("lattice_objective", f64),
        ("gain", f64),
        ("precompute_s", f64),
        ("lattice_s", f64),
        ("optimise_s", f64),
        ("planning_s", f64),
        ("snapshot_capture_ns", u64),
        ("published_ns", u64),
        ("note", u8 * NOTE_BYTES),
    ]


class AckEvent(Payload):
    _fields_ = [
        ("contract", u32),
        ("kind", u32),
        ("frame", u64),
        ("next_frame", u64),
        ("epoch", u64),
    ]


class TrackingSample(Payload):
    _fields_ = [
        ("contract", u32),
        ("_reserved", u32),
        ("sample", u64),
        ("plan", u64),
        ("t_s", f64),
        ("planned", vec3),
        ("reported", vec3),
    ]


class ExecutorReport(Payload):
    _fields_ = [
        ("contract", u32),
        ("kind", u32),
        ("ended", u32),
        ("_reserved", u32),
        ("t_s", f64),
    ] + [
        (name, u64)
        for name in (
            "origin_unix_ns",
            "tracking_samples",
            "setpoints_sent",
            "heartbeats",
            "frames_received",
            "garbage_bytes",
            "crc_errors",
            "unknown_messages",
            "malformed",
            "non_finite",
            "foreign",
            "link_losses",
            "pilot_takeovers",
            "camera_triggers",
        )
    ]


class StatusEvent(Payload):
    _fields_ = [
        ("contract", u32),
        ("kind", u32),
        ("plan", u64),
        ("frames", u64),
        ("t_s", f64),
        ("value", f64),
        ("role", u32),
        ("_reserved", u32),
        ("incarnation", u64),
    ]


PAYLOADS = (
    CaptureEvent,
    BatchHeader,
    WireMeasurement,
    FrameHeader,
    ImageHeader,
    SnapshotHeader,
    WindowRequest,
    WindowHeader,
    PlanRequest,
    PlanHeader,
    AckEvent,
    TrackingSample,
    ExecutorReport,
    StatusEvent,
)
