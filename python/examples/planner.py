#!/usr/bin/env python3
"""A greedy informative planner in Python, swapped in through the config:

    [pipeline.commands]
    planner = ["python3", "python/examples/planner.py"]

It takes the launcher's standard arguments (the ones it does not need are ignored), announces
itself (STARTED), and answers each plan request from the newest snapshot (in lockstep, one that
holds `frames_required` frames): among a lattice of candidate poses it flies to the one whose
camera footprint removes the most variance, Tr(P) before minus after a Kalman update of the
snapshot's covariance, per second of flight. The plan is one smooth segment (zero velocity at
both ends) within the speed and acceleration limits. It resends its plans to a restarted
recorder, and leaves on FINISHED or SIGTERM. A restarted planner keeps no plans of its
predecessor: the executor asks again for the one it waits for.
"""

import argparse
import ctypes
import math
import os
import sys
import time
import tomllib

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import iceoryx2 as iox2  # noqa: E402
import numpy as np  # noqa: E402

from terrain_ipp import contract as c  # noqa: E402
from terrain_ipp.bus import Snapshot, SnapshotError, node, open_service  # noqa: E402


class Model:
    """What the planner needs of the config: grid, sensor, flight limits."""

    def __init__(self, cfg):
        g, s, f, p = cfg["grid"], cfg["sensor"], cfg["flight"], cfg["planning"]
        self.rows, self.cols, self.res = g["rows"], g["cols"], g["resolution_m"]
        self.origin = (g["origin_x_m"], g["origin_y_m"])
        self.noise_a, self.noise_b = s["noise_a"], s["noise_b_per_m"]
        self.half_tan = (math.tan(math.radians(s["fov_x_deg"]) / 2), math.tan(math.radians(s["fov_y_deg"]) / 2))
        self.envelopes = sorted((e["above_altitude_m"], e["downsample"]) for e in s.get("envelopes", []))
        self.bounds = (f["x_min_m"], f["x_max_m"], f["y_min_m"], f["y_max_m"])
        self.alt = (f["altitude_min_m"], f["altitude_max_m"])
        self.period = 1.0 / f["camera_rate_hz"]
        self.vmax, self.amax = p["max_speed_mps"], p["max_accel_mps2"]
        self.coeffs, self.derivative = p["polynomial_coeffs"], p["minimised_derivative"]

    def candidates(self):
        x0, x1, y0, y1 = self.bounds
        # Keep a margin inside the bounds: the executor refuses a plan that leaves them.
        xs = np.linspace(x0 + 0.1 * (x1 - x0), x1 - 0.1 * (x1 - x0), 6)
        ys = np.linspace(y0 + 0.1 * (y1 - y0), y1 - 0.1 * (y1 - y0), 6)
        alts = np.linspace(self.alt[0] + 0.25 * (self.alt[1] - self.alt[0]), self.alt[1] * 0.9, 3)
        return [(x, y, a) for x in xs for y in ys for a in alts]

    def measurement(self, pose):
        """H (m x n) and the noise variance of a capture at `pose`: one row per block of cells
        in the footprint (blocks of the envelope's downsampling at that altitude)."""
        x, y, h = pose
        d = 1
        for above, ds in self.envelopes:
            if h > above:
                d = ds
        hx, hy = h * self.half_tan[0], h * self.half_tan[1]
        col0 = max(0, int(math.floor((x - hx - self.origin[0]) / self.res + 0.5)))
        col1 = min(self.cols, int(math.ceil((x + hx - self.origin[0]) / self.res + 0.5)))
        row0 = max(0, int(math.floor((y - hy - self.origin[1]) / self.res + 0.5)))
        row1 = min(self.rows, int(math.ceil((y + hy - self.origin[1]) / self.res + 0.5)))
        rows = []
        for r in range(row0, row1, d):
            for col in range(col0, col1, d):
                cells = [rr * self.cols + cc for rr in range(r, min(r + d, row1)) for cc in range(col, min(col + d, col1))]
                row = np.zeros(self.rows * self.cols)
                row[cells] = 1.0 / len(cells)
                rows.append(row)
        noise = self.noise_a * (1.0 - math.exp(-self.noise_b * h))
        return np.array(rows), noise

    def gain(self, cov, pose):
        """Tr(P) removed by a capture at `pose`."""
        H, noise = self.measurement(pose)
        if len(H) == 0:
            return 0.0
        PH = cov @ H.T
        S = H @ PH + noise * np.eye(len(H))
        return float(np.sum(PH * np.linalg.solve(S, PH.T).T))

    def duration(self, a, b):
        """Shortest time for the smooth segment a -> b within the speed and acceleration limits
        (peak speed 1.5 d / T, peak acceleration 6 d / T^2), at least one camera period."""
        d = math.dist(a, b)
        return max(1.5 * d / self.vmax, math.sqrt(6.0 * d / self.amax), self.period) * 1.05

    def coefficients(self, a, b):
        """p(tau) = a + (b - a)(3 tau^2 - 2 tau^3), per axis, `coeffs` ascending powers."""
        out = []
        for axis in range(3):
            k = [0.0] * self.coeffs
            k[0], k[2], k[3] = a[axis], 3.0 * (b[axis] - a[axis]), -2.0 * (b[axis] - a[axis])
            out += k
        return out


class Planner:
    def __init__(self, args, model):
        self.args, self.model = args, model
        self.node = node(args.domain, f"planner-py-{os.getpid()}")
        self.requests = open_service(self.node, "plan_request", c.PlanRequest).subscriber_builder().create()
        self.snapshots = (
            open_service(self.node, "snapshot", iox2.Slice[ctypes.c_double], c.SnapshotHeader)
            .subscriber_builder()
            .create()
        )
        plans = open_service(self.node, "plan", iox2.Slice[ctypes.c_double], c.PlanHeader)
        self.plans = plans.publisher_builder().initial_max_slice_len(7 + 3 * model.coeffs).create()
        status = open_service(self.node, "status", c.StatusEvent)
        self.status_in = status.subscriber_builder().create()
        self.status_out = status.publisher_builder().create()
        self.latest = None
        self.pending = None
        self.published = {}  # plan -> (header, values)
        self.finished = False

    def announce(self):
        e = c.StatusEvent(contract=c.CONTRACT_VERSION, kind=c.STATUS.STARTED, role=c.ROLE.planner)
        e.incarnation = self.args.incarnation
        e.frames = len(self.published)
        self.status_out.send_copy(e)

    def refresh(self):
        while True:
            try:
                sample = self.snapshots.receive()
                if sample is None:
                    return
                s = Snapshot(sample)
            except SnapshotError as e:
                print(f"planner.py: refused snapshot: {e}", file=sys.stderr)
                continue
            if s.tiled:
                s.release()
                raise SystemExit(
                    "planner.py: the map is tiled (mapping.representation); this example plans on "
                    "the dense covariance only"
                )
            if s.header.rows != self.model.rows or s.header.cols != self.model.cols:
                print(f"planner.py: refused snapshot: {s.header.rows} x {s.header.cols} map", file=sys.stderr)
                s.release()
                continue
            if self.latest is not None:
                self.latest.release()
            self.latest = s

    def send(self, header, values):
        out = self.plans.loan_slice_uninit(len(values))
        ctypes.memmove(ctypes.addressof(out.user_header().contents), ctypes.addressof(header), ctypes.sizeof(header))
        (ctypes.c_double * len(values)).from_address(out.payload().as_ptr())[:] = values
        out.assume_init().send()

    def answer(self, request, received):
        m, snap = self.model, self.latest
        start = tuple(request.start)
        best = None
        cands = m.candidates()
        for pose in cands:
            T = m.duration(start, pose)
            rate = m.gain(snap.cov, pose) / T
            if best is None or rate > best[0]:
                best = (rate, pose, T)
        rate, goal, T = best
        values = list(start) + list(goal) + [T] + m.coefficients(start, goal)
        h = c.PlanHeader(contract=c.CONTRACT_VERSION, plan=request.plan, waypoints=2, segments=1)
        h.coeffs, h.derivative = m.coeffs, m.derivative
        h.snapshot_version = h.snapshot_newest = snap.header.version
        h.evaluations = len(cands)
        h.objective, h.gain, h.lattice_objective = rate, rate * T, float("nan")
        h.planning_s = time.monotonic() - received
        h.snapshot_capture_ns = snap.header.capture_ns
        h.published_ns = time.monotonic_ns()
        self.send(h, values)
        self.published[request.plan] = (h, values)
        print(f"planner.py: plan {request.plan} to ({goal[0]:.1f}, {goal[1]:.1f}, {goal[2]:.1f}) m in {T:.1f} s, gain {rate * T:.3f}", file=sys.stderr, flush=True)

    def step(self):
        while (sample := self.status_in.receive()) is not None:
            e = sample.payload().contents
            if e.kind == c.STATUS.FINISHED:
                self.finished = True
            elif e.kind == c.STATUS.STARTED and e.role == c.ROLE.recorder:
                for plan in sorted(p for p in self.published if p >= e.plan):
                    self.send(*self.published[plan])
        while (sample := self.requests.receive()) is not None:
            r = c.PlanRequest.from_buffer_copy(sample.payload().contents)
            if r.contract != c.CONTRACT_VERSION:
                print(f"planner.py: refused request: contract {r.contract}", file=sys.stderr)
                continue
            self.pending = (r, time.monotonic())
        if self.pending is not None and self.pending[0].plan in self.published:
            self.send(*self.published[self.pending[0].plan])
            self.pending = None
        self.refresh()
        if self.pending is None or self.latest is None:
            return
        r, received = self.pending
        if self.args.clock == "lockstep" and self.latest.header.next_frame < r.frames_required:
            return
        self.pending = None
        self.answer(r, received)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True)
    p.add_argument("--domain", required=True)
    p.add_argument("--clock", default="lockstep")
    p.add_argument("--incarnation", type=int, default=0)
    args, _ = p.parse_known_args()
    try:
        with open(args.config, "rb") as f:
            model = Model(tomllib.load(f))
    except (OSError, tomllib.TOMLDecodeError, KeyError) as e:
        print(f"planner.py: config {args.config}: {e!r}", file=sys.stderr)
        return 2
    planner = Planner(args, model)
    planner.announce()
    while not planner.finished:
        try:
            planner.node.wait(iox2.Duration.from_millis(2))
        except iox2.NodeWaitFailure:
            break
        planner.step()
    if planner.latest is not None:
        planner.latest.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
