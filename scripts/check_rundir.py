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


def main():
    if len(sys.argv) != 2:
        fail("usage: check_rundir.py RUN_DIR")
    run = Path(sys.argv[1])
    summary = json.loads((run / "summary.json").read_text())
    rows, cols = summary["grid"]["rows"], summary["grid"]["cols"]
    n = rows * cols
    mean = np.load(run / "map_mean.npy")
    cov = np.load(run / "map_cov.npy")
    truth = np.load(run / "ground_truth.npy")
    if mean.shape != (rows, cols) or truth.shape != (rows, cols):
        fail(f"map_mean.npy {mean.shape} / ground_truth.npy {truth.shape}, expected {(rows, cols)}")
    if cov.shape != (n, n):
        fail(f"map_cov.npy has shape {cov.shape}, expected {(n, n)}")
    if not np.array_equal(cov, cov.T):
        fail("map_cov.npy is not symmetric")
    np.linalg.cholesky(cov)  # raises if not positive definite

    with open(run / "metrics.csv") as f:
        metrics = list(csv.DictReader(f))
    if not metrics:
        fail("metrics.csv has no rows")
    last = metrics[-1]
    trace = float(np.trace(cov))
    if abs(float(last["trace"]) - trace) > 1e-9 * max(1.0, trace):
        fail(f"metrics.csv final trace {last['trace']} != trace of map_cov.npy {trace}")
    err = truth - mean
    rmse = float(np.sqrt(np.mean(err ** 2)))
    if abs(float(last["rmse"]) - rmse) > 1e-9:
        fail(f"metrics.csv final rmse {last['rmse']} != recomputed {rmse}")
    var = np.diag(cov).reshape(rows, cols)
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
