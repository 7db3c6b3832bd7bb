#!/usr/bin/env python3
"""Loads every file of a terrain-ipp run directory with numpy and checks they agree.

Usage: python3 scripts/check_rundir.py RUN_DIR
Exits non-zero with a message naming the file when anything is missing or inconsistent.
"""
import csv
import json
import sys
from pathlib import Path

import numpy as np


def fail(msg):
    print(f"check_rundir: {msg}", file=sys.stderr)
    sys.exit(1)


def tiled_variances(run, rows, cols):
    """The variances of a tiled map's block files (map_cov_index.npy, map_cov_blocks.npy)."""
    index = np.load(run / "map_cov_index.npy")
    blocks = np.load(run / "map_cov_blocks.npy", mmap_mode="r")
    tile = int(round(np.sqrt(blocks.shape[1])))
    if index.ndim != 2 or index.shape[1] != 5 or blocks.shape[1:] != (tile * tile,) * 2:
        fail(f"map_cov_index.npy {index.shape} / map_cov_blocks.npy {blocks.shape} do not fit")
    if index[:, 4].max() >= len(blocks) or index[:, 4].min() < 0:
        fail("map_cov_index.npy names a block past map_cov_blocks.npy")
    trows, tcols = -(-rows // tile), -(-cols // tile)
    full = np.zeros((trows * tile, tcols * tile))
    own = index[(index[:, 2] == 0) & (index[:, 3] == 0)]
    if len(own) != trows * tcols:
        fail(f"map_cov_index.npy has {len(own)} diagonal blocks for {trows} x {tcols} tiles")
    for tr, tc, _, _, k in own:
        b = np.asarray(blocks[k])
        if not np.array_equal(b, b.T):
            fail(f"diagonal block of tile ({tr}, {tc}) is not symmetric")
        full[tr * tile:(tr + 1) * tile, tc * tile:(tc + 1) * tile] = np.diag(b).reshape(tile, tile)
    return full[:rows, :cols]


def main():
    if len(sys.argv) != 2:
        fail("usage: check_rundir.py RUN_DIR")
    run = Path(sys.argv[1])
    summary = json.loads((run / "summary.json").read_text())
    rows, cols = summary["grid"]["rows"], summary["grid"]["cols"]
    n = rows * cols
    mean = np.load(run / "map_mean.npy")
    truth = np.load(run / "ground_truth.npy")
    var = np.load(run / "map_var.npy")
    for name, a in (("map_mean", mean), ("ground_truth", truth), ("map_var", var)):
        if a.shape != (rows, cols):
            fail(f"{name}.npy has shape {a.shape}, expected {(rows, cols)}")
    if (run / "map_cov.npy").exists():
        cov = np.load(run / "map_cov.npy")
        if cov.shape != (n, n):
            fail(f"map_cov.npy has shape {cov.shape}, expected {(n, n)}")
        if not np.array_equal(cov, cov.T):
            fail("map_cov.npy is not symmetric")
        np.linalg.cholesky(cov)  # raises if not positive definite
        diag = np.diag(cov).reshape(rows, cols)
    else:
        diag = tiled_variances(run, rows, cols)
    if not np.array_equal(diag, var):
        fail("map_var.npy is not the covariance's diagonal")

    with open(run / "metrics.csv") as f:
        metrics = list(csv.DictReader(f))
    if not metrics:
        fail("metrics.csv has no rows")
    last = metrics[-1]
    trace = float(var.sum())
    if abs(float(last["trace"]) - trace) > 1e-9 * max(1.0, trace):
        fail(f"metrics.csv final trace {last['trace']} != trace of the covariance {trace}")
    err = truth - mean
    rmse = float(np.sqrt(np.mean(err ** 2)))
    if abs(float(last["rmse"]) - rmse) > 1e-9:
        fail(f"metrics.csv final rmse {last['rmse']} != recomputed {rmse}")
    mll = float(np.mean(0.5 * np.log(2 * np.pi * var) + err ** 2 / (2 * var)))
    if abs(float(last["mll"]) - mll) > 1e-9:
        fail(f"metrics.csv final mll {last['mll']} != recomputed {mll}")

    with open(run / "measurements.csv") as f:
        meas = list(csv.DictReader(f))
    if len(meas) != summary["measurements"]:
        fail(f"measurements.csv has {len(meas)} rows, summary.json says {summary['measurements']}")
    for m in meas:
        r, c, br, bc = (int(m[k]) for k in ("row", "col", "block_rows", "block_cols"))
        if not (0 <= r and r + br <= rows and 0 <= c and c + bc <= cols):
            fail(f"measurements.csv block out of range: {m}")
    plans_path = run / "plans.csv"
    if plans_path.exists():
        with open(plans_path) as f:
            plans = list(csv.DictReader(f))
        if len(plans) != summary["plans"]:
            fail(f"plans.csv has {len(plans)} rows, summary.json says {summary['plans']}")
        with open(run / "plan_points.csv") as f:
            points = list(csv.DictReader(f))
        known = {p["plan"] for p in plans}
        captures = {}
        for q in points:
            if q["plan"] not in known:
                fail(f"plan_points.csv names plan {q['plan']}, not in plans.csv")
            if q["list"] == "measurement_times_s":
                captures[q["plan"]] = captures.get(q["plan"], 0) + 1
        for p in plans:
            if captures.get(p["plan"], 0) != int(p["measurements"]):
                fail(f"plan {p['plan']}: plans.csv says {p['measurements']} measurements, "
                     f"plan_points.csv lists {captures.get(p['plan'], 0)}")
    print(f"check_rundir: {run} OK ({len(metrics)} frames, {len(meas)} measurements, Tr(P) = {trace:.4f})")


if __name__ == "__main__":
    main()
