#!/usr/bin/env python3
"""Prints Tr(P) and the variance map's extremes as a mission flies, reading every snapshot in
place in shared memory (no copy of a dense map; a tiled map's snapshots carry the cells that
changed, which terrain_ipp.bus.TiledMap applies to its copy of the whole map).

    terrain-ipp mission --config configs/quick.toml      # logs "... started in domain tippNxM"
    .venv/bin/python3 python/examples/watch_map.py --domain tippNxM

It leaves when the recorder announces FINISHED, on Ctrl-C, or once fusion has been gone for
--grace-s seconds (a fusion being restarted comes back sooner). --save-mean FILE writes the last map's mean as .npy on the way out.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from terrain_ipp.bus import SnapshotError, SnapshotReader, TiledMap  # noqa: E402


def describe(h, var, trace):
    lo = np.unravel_index(int(np.argmin(var)), var.shape)
    hi = np.unravel_index(int(np.argmax(var)), var.shape)
    return (
        f"snapshot {h.version:4d}  frames {h.frames_fused:4d}  t = {h.t_s:7.1f} s  "
        f"Tr(P) = {trace:10.4f}  variance min {var[lo]:.4f} at {tuple(map(int, lo))}  "
        f"max {var[hi]:.4f} at {tuple(map(int, hi))}"
    )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--domain",
        required=True,
        help="the mission's iceoryx2 domain; `-`: read it from the first line of stdin (start "
        "the watcher first, pipe the launcher's domain in, and nothing is missed)",
    )
    p.add_argument("--grace-s", type=float, default=10.0, help="leave after fusion is gone this long")
    p.add_argument("--save-mean", metavar="FILE", help="write the last mean here (.npy)")
    args = p.parse_args()

    domain = args.domain
    if domain == "-":
        domain = sys.stdin.readline().strip()
        if not domain:
            print("watch_map: --domain -: stdin closed before a domain was given", file=sys.stderr)
            return 1
    try:
        reader = SnapshotReader(domain, f"watch-map-{os.getpid()}")
    except Exception as e:  # the binding raises its own error types, one per failure
        print(f"watch_map: cannot open the snapshots of domain `{domain}`: {e!r}", file=sys.stderr)
        return 1
    last = None  # a dense map's newest snapshot, held in place
    tiled = TiledMap()
    gone_since = None
    while reader.wait(0.01):
        while True:
            try:
                s = reader.receive()
            except SnapshotError as e:
                print(f"watch_map: refused a snapshot: {e}", file=sys.stderr)
                continue
            if s is None:
                break
            if s.tiled:
                if tiled.take(s):
                    print(describe(tiled.header, tiled.variance, tiled.trace()), flush=True)
                else:
                    print(f"snapshot {s.header.version:4d}  missed the one before: waiting for "
                          "the whole map", flush=True)
                s.release()
                continue
            # Checks that the arrays view the sample, not a copy of it.
            assert s.mean.ctypes.data == s.address and not s.mean.flags.owndata
            print(describe(s.header, s.variance, s.trace()), flush=True)
            if last is not None:
                last.release()
            last = s
        if reader.poll_status():
            break
        if reader.publishers() > 0:
            gone_since = None
        elif last is not None or tiled.last is not None:
            gone_since = gone_since or time.monotonic()
            if time.monotonic() - gone_since > args.grace_s:
                break
    if last is not None:
        h, mean, trace = last.header, last.mean, last.trace()
    elif tiled.last is not None:
        if tiled.header is None:
            print(f"watch_map: the last map held is snapshot {tiled.last.version}'s; later "
                  "ones were missed", file=sys.stderr)
        h, mean, trace = tiled.last, tiled.mean, tiled.trace()
    else:
        print("watch_map: no snapshot received", file=sys.stderr)
        return 1
    print(f"last snapshot {h.version} after {h.frames_fused} frames: Tr(P) = {trace:.4f}")
    if args.save_mean:
        np.save(args.save_mean, np.array(mean))
    if last is not None:
        last.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
