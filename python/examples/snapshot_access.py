#!/usr/bin/env python3
"""Times reading a map snapshot from Python: numpy views of the sample's shared memory
(terrain_ipp.bus.Snapshot) next to bytes()-copying the payload first.

    .venv/bin/python3 python/examples/snapshot_access.py [--cells 1600] [--repeats 20]

A publisher in this process sends snapshots of `cells` cells (1600: mean and covariance are
20.5 MB) in a private iceoryx2 domain; the subscriber receives each (`repeats` of them) and
reports the median time of each way of reading it.
"""

import argparse
import ctypes
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import iceoryx2 as iox2  # noqa: E402
import numpy as np  # noqa: E402

from terrain_ipp import CONTRACT_VERSION  # noqa: E402
from terrain_ipp.bus import Snapshot, node, open_snapshots  # noqa: E402


def publisher(n, cells):
    count = cells + cells * cells
    service = (
        n.service_builder(iox2.ServiceName.new("terrain-ipp/v%d/snapshot" % CONTRACT_VERSION))
        .publish_subscribe(iox2.Slice[ctypes.c_double])
        .user_header(__import__("terrain_ipp").SnapshotHeader)
        .enable_safe_overflow(True)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .open_or_create()
    )
    return service, service.publisher_builder().initial_max_slice_len(count).create()


def send(publisher, version, values, side):
    sample = publisher.loan_slice_uninit(len(values))
    h = sample.user_header().contents
    h.contract, h.version, h.rows, h.cols = CONTRACT_VERSION, version, side, side
    ptr = sample.payload().as_ptr()
    np.ctypeslib.as_array((ctypes.c_double * len(values)).from_address(ptr))[:] = values
    sample.assume_init().send()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cells", type=int, default=1600, help="map cells (a square grid)")
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    side = int(round(args.cells**0.5))
    if side * side != args.cells:
        print(f"snapshot_access: --cells {args.cells} is not a square grid", file=sys.stderr)
        return 2
    n = node(f"snapbench{os.getpid()}", "snapshot-access")
    service, pub = publisher(n, args.cells)
    subscriber = open_snapshots(n).subscriber_builder().create()
    values = np.random.default_rng(1).random(args.cells + args.cells**2)
    views, copies, checks = [], [], []
    for version in range(args.repeats):
        send(pub, version, values, side)
        sample = subscriber.receive()
        t0 = time.perf_counter()
        s = Snapshot(sample)
        tr_view = float(np.trace(s.cov))
        t1 = time.perf_counter()
        count = sample.header.number_of_elements
        raw = bytes(memoryview((ctypes.c_double * count).from_address(sample.payload().as_ptr())))
        flat = np.frombuffer(raw, dtype=np.float64)
        tr_copy = float(np.trace(flat[args.cells :].reshape(args.cells, args.cells)))
        t2 = time.perf_counter()
        views.append(t1 - t0)
        copies.append(t2 - t1)
        checks.append(tr_view == tr_copy and s.mean.ctypes.data == s.address)
        s.release()
    size_mb = (args.cells + args.cells**2) * 8 / 1e6
    print(f"snapshot of {args.cells} cells ({size_mb:.1f} MB), median of {args.repeats}:")
    print(f"  numpy view of shared memory + Tr(P): {statistics.median(views) * 1e6:10.1f} us")
    print(f"  bytes() copy + numpy + Tr(P):        {statistics.median(copies) * 1e6:10.1f} us")
    if not all(checks):
        print("snapshot_access: the view and the copy disagree", file=sys.stderr)
        return 1
    del subscriber, pub, service
    return 0


if __name__ == "__main__":
    sys.exit(main())
