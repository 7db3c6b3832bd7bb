#!/usr/bin/env python3
"""The mission in the Rerun viewer: map mean and variance, the flown path, captures and plans,
live during the flight and as a recording the same viewer opens afterwards.

The launcher starts it with ``mission --viewer`` (or ``[pipeline] viewer = [...]``), appending
``--domain D --config C --out DIR``; it writes ``DIR/recording.rrd``, which the launcher moves
into the run directory. Live: ``--connect URL`` streams to a running viewer (``rerun`` on a
ground station listens on ``rerun+http://HOST:9876/proxy``), ``--serve`` hosts the web viewer
here (``http://localhost:9090``). It reads the ``frames`` and ``plan`` streams: a reader of a
stream must keep up, so it only copies and hands on; Rerun logs in its own thread.
"""

import argparse
import ctypes
import os
import sys
import tomllib

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import iceoryx2 as iox2  # noqa: E402
import numpy as np  # noqa: E402
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from terrain_ipp import contract as c  # noqa: E402
from terrain_ipp.bus import Snapshot, SnapshotError, node, open_service, open_snapshots  # noqa: E402

# Map colours: bare soil to full green for the mean (the paper's units, 0..1), dark to bright
# for the variance (log scale).
SOIL, GREEN = np.array([150, 105, 60]), np.array([40, 170, 60])
DARK, BRIGHT = np.array([20, 30, 90]), np.array([250, 230, 80])


def shade(values, lo, hi, a, b):
    t = np.clip((values - lo) / max(hi - lo, 1e-12), 0.0, 1.0)[..., None]
    return (a + t * (b - a)).astype(np.uint8)


class Grid:
    def __init__(self, config):
        g = config["grid"]
        self.rows, self.cols = g["rows"], g["cols"]
        self.res = g["resolution_m"]
        self.x0, self.y0 = g["origin_x_m"], g["origin_y_m"]
        self.n = self.rows * self.cols
        r, col = np.divmod(np.arange(self.n), self.cols)
        self.centres = np.stack(
            [self.x0 + col * self.res, self.y0 + r * self.res, np.zeros(self.n)], axis=1
        )


class Viewer:
    def __init__(self, args, config):
        self.grid = Grid(config)
        self.threshold = config["metrics"]["interesting_threshold"]
        self.var_top = None
        self.path = []
        self.frames = 0
        self.plans = 0
        n = node(args.domain, f"viewer-{os.getpid()}")
        self.node = n
        self.frame_sub = open_service(n, "frames", iox2.Slice[ctypes.c_double], c.FrameHeader)
        self.frame_sub = self.frame_sub.subscriber_builder().create()
        plans = open_service(n, "plan", iox2.Slice[ctypes.c_double], c.PlanHeader)
        self.plan_sub = plans.subscriber_builder().create()
        self.status = open_service(n, "status", c.StatusEvent).subscriber_builder().create()
        self.finished = False
        # A tiled map's frame reports carry only the cells their frame changed: applied in
        # fusion's order to the whole map, which a key frame (a whole-map snapshot) of the
        # frame before, or of the frame itself, gives.
        self.tiled = config.get("mapping", {}).get("representation") == "tiled"
        self.snapshots = open_snapshots(n).subscriber_builder().create() if self.tiled else None
        self.mean = self.var = None
        self.applied = 0

    def log_static(self):
        g = self.grid
        rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        x0, y0 = g.x0 - g.res / 2, g.y0 - g.res / 2
        x1, y1 = x0 + g.cols * g.res, y0 + g.rows * g.res
        corners = [[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]]
        rr.log("world/field", rr.LineStrips3D([corners], colors=[[200, 200, 200]]), static=True)

    def adopt_snapshot(self, frames_fused):
        """Takes as the map the newest key frame waiting (a tiled map's snapshot of the whole
        map) if it is the map after `frames_fused` fused frames or the one before."""
        adopted = False
        while (sample := self.snapshots.receive()) is not None:
            try:
                snap = Snapshot(sample)
            except SnapshotError as e:
                print(f"viewer: skipped snapshot: {e}", file=sys.stderr)
                sample.delete()
                continue
            have = snap.header.frames_fused
            if snap.tiled and snap.whole and have in (frames_fused - 1, frames_fused):
                self.mean, self.var = snap.mean.copy(), snap.variance.copy()
                self.applied = have
                adopted = True
            snap.release()
        return adopted

    def on_frame(self, sample):
        h = c.FrameHeader.from_buffer_copy(sample.user_header().contents)
        g = self.grid
        k = h.rows * h.cols
        count = sample.header.number_of_elements
        if (h.contract != c.CONTRACT_VERSION or count < 2 * k
                or h.row + h.rows > g.rows or h.col + h.cols > g.cols):
            print(f"viewer: skipped frame {h.frame}: contract {h.contract}, {count} values, "
                  f"{h.rows} x {h.cols} cells at ({h.row}, {h.col})", file=sys.stderr)
            sample.delete()
            return
        values = np.ctypeslib.as_array(
            (ctypes.c_double * (2 * k)).from_address(sample.payload().as_ptr())
        ).copy() if k else np.zeros(0)
        sample.delete()
        rows, cols = slice(h.row, h.row + h.rows), slice(h.col, h.col + h.cols)
        if self.tiled:
            # The cells the frame changed, applied in fusion's order to the map held.
            adopted = False
            if self.mean is None or h.frames_fused > self.applied + 1:
                adopted = self.adopt_snapshot(h.frames_fused)
            if self.mean is None or h.frames_fused > self.applied + 1:
                print(f"viewer: skipped frame {h.frame}: it changes part of a map this viewer "
                      f"does not hold yet (fused frame {h.frames_fused})", file=sys.stderr)
                return
            if h.frames_fused == self.applied + 1:
                self.mean[rows, cols] = values[:k].reshape(h.rows, h.cols)
                self.var[rows, cols] = values[k:].reshape(h.rows, h.cols)
                self.applied = h.frames_fused
            elif not (adopted and self.applied == h.frames_fused):
                return  # a replay of a frame shown
            mean, var = self.mean, self.var
        elif k == g.n:
            # A dense map's report is the whole map after its frame.
            mean = values[:k].reshape(g.rows, g.cols)
            var = values[k:].reshape(g.rows, g.cols)
            self.var = var
        else:
            print(f"viewer: skipped frame {h.frame}: {h.rows} x {h.cols} cells of a dense map, "
                  "which reports every cell", file=sys.stderr)
            return
        rr.set_time("mission_time", duration=h.t_s)
        rr.set_time("frame", sequence=h.frame)
        # Row 0 is the map's southmost row; an image's first row is its top.
        rr.log("map/mean", rr.Image(shade(mean[::-1], 0.0, 1.0, SOIL, GREEN)))
        # Log scale over three decades below the first map's largest variance: the small
        # variances of mapped cells stay apart, and the maps of a mission stay comparable.
        self.var_top = self.var_top or float(np.log10(var.max()))
        log_var = np.log10(np.maximum(var, 1e-300))
        rr.log("map/variance", rr.Image(shade(log_var[::-1], self.var_top - 3, self.var_top, DARK, BRIGHT)))
        colours = shade(mean.ravel(), 0.0, 1.0, SOIL, GREEN)
        rr.log("world/map", rr.Points3D(g.centres, colors=colours, radii=g.res / 2))
        pose = list(h.pose)
        self.path.append(pose)
        rr.log("world/captures", rr.Points3D(self.path, colors=[[230, 60, 60]], radii=0.25))
        rr.log("world/path", rr.LineStrips3D([self.path], colors=[[230, 60, 60]]))
        rr.log("metrics/trace", rr.Scalars(float(var.sum())))
        rr.log("metrics/trace_interesting", rr.Scalars(float(var[mean >= self.threshold].sum())))
        rr.log("log", rr.TextLog(
            f"frame {h.frame} at ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.2f}) m: "
            f"{h.measurements} measurements, Tr(P) = {var.sum():.4f}"
        ))
        self.frames += 1

    def on_plan(self, sample):
        h = c.PlanHeader.from_buffer_copy(sample.user_header().contents)
        w, lw = h.waypoints, h.lattice_waypoints
        count = sample.header.number_of_elements
        if h.contract != c.CONTRACT_VERSION or count < 3 * (w + lw):
            print(f"viewer: skipped plan {h.plan}", file=sys.stderr)
            return
        values = np.ctypeslib.as_array(
            (ctypes.c_double * (3 * (w + lw))).from_address(sample.payload().as_ptr())
        ).copy()
        sample.delete()
        waypoints = values[: 3 * w].reshape(w, 3)
        lattice = values[3 * w:].reshape(lw, 3)
        rr.log("world/plan", rr.LineStrips3D([waypoints], colors=[[60, 120, 230]]))
        rr.log("world/plan/lattice", rr.Points3D(lattice, colors=[[120, 120, 240]], radii=0.2))
        self.plans += 1

    def poll(self):
        busy = False
        while (s := self.frame_sub.receive()) is not None:
            self.on_frame(s)
            busy = True
        while (s := self.plan_sub.receive()) is not None:
            self.on_plan(s)
            busy = True
        while (s := self.status.receive()) is not None:
            if s.payload().contents.kind == c.STATUS.FINISHED:
                self.finished = True
        return busy


def blueprint():
    """The flight in 3-D beside the two maps, Tr(P) and the frame log; the time panel follows
    the newest frame."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="flight"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="map/mean", name="map mean"),
                rrb.Spatial2DView(origin="map/variance", name="map variance"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="metrics", name="Tr(P)"),
                rrb.TextLogView(origin="log", name="frames"),
            ),
            column_shares=[3, 2, 2],
        ),
        rrb.TimePanel(timeline="mission_time", play_state="following"),
        collapse_panels=True,
    )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", required=True)
    p.add_argument("--config", required=True, help="the mission's resolved config.toml")
    p.add_argument("--out", required=True, help="folder of recording.rrd")
    p.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer")
    p.add_argument("--serve", action="store_true", help="host the web viewer on port 9090")
    args, _standard = p.parse_known_args()

    with open(args.config, "rb") as f:
        config = tomllib.load(f)
    os.makedirs(args.out, exist_ok=True)
    recording = os.path.join(args.out, "recording.rrd")
    rr.init("terrain-ipp", recording_id=args.domain)
    sinks = [rr.FileSink(recording)]
    if args.connect:
        sinks.append(rr.GrpcSink(args.connect))
    rr.set_sinks(*sinks, default_blueprint=blueprint())
    if args.serve:
        url = rr.serve_grpc()
        rr.serve_web_viewer(open_browser=False, connect_to=url)
        print(f"viewer: web viewer at http://localhost:9090 ({url})", file=sys.stderr)
    try:
        v = Viewer(args, config)
    except Exception as e:  # the binding raises its own error types
        print(f"viewer: cannot open the mission's services in `{args.domain}`: {e!r}",
              file=sys.stderr)
        return 1
    v.log_static()
    print(f"viewer: ready, recording to {recording}", file=sys.stderr, flush=True)
    while not v.finished:
        if not v.poll():
            try:
                v.node.wait(iox2.Duration.from_millis(10))
            except iox2.NodeWaitFailure:
                break
    v.poll()
    # Flushes the sinks: the recording is whole when the process ends.
    rr.rerun_shutdown()
    trace = "none" if v.var is None else f"{v.var.sum():.6f}"
    print(f"viewer: {v.frames} frames, {v.plans} plans recorded, last Tr(P) = {trace}",
          file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
