#!/usr/bin/env python3
"""Runs `terrain-ipp sim` for several seeds and planners and tabulates the results.

Usage: scripts/seed_sweep.py [--config configs/paper-sim.toml] [--seeds 1-10]
                             [--planners cmaes,lattice,coverage] [--out runs/sweep]

Writes DIR/<planner>-<seed>/ (one run directory each, reused if its summary.json exists) and
DIR/sweep.md: per-seed final Tr(P) and RMSE, means of the final and time-averaged metrics beside
the paper's Table I, the wall time of each mission, and the checks of issue 3 (CMA-ES below
coverage on every seed and below lattice-only on average, in Tr(P) and RMSE). Exits non-zero when
a check fails. Standard library only.
"""

import argparse
import json
import pathlib
import statistics
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
METRICS = ["trace", "rmse", "wrmse", "mll", "wmll"]
# Table I of the paper (time-averaged, 30 trials, the authors' noise model).
PAPER = {
    "lattice": [56.193, 0.0624, 0.0622, -0.880, -0.881],
    "cmaes": [46.780, 0.0541, 0.0536, -0.976, -0.981],
    "coverage": [165.121, 0.0972, 0.0972, -0.685, -0.688],
}


def seeds(spec):
    out = []
    for part in spec.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/paper-sim.toml")
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--planners", default="cmaes,lattice,coverage")
    ap.add_argument("--out", default="runs/sweep")
    ap.add_argument("--exe", help="a built terrain-ipp to use instead of building one")
    args = ap.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    planners = args.planners.split(",")
    seed_list = seeds(args.seeds)

    if args.exe:
        exe = pathlib.Path(args.exe).resolve()
    else:
        subprocess.run(["cargo", "build", "--release", "--quiet"], cwd=ROOT, check=True)
        exe = ROOT / "target" / "release" / "terrain-ipp"

    results = {}
    for planner in planners:
        for seed in seed_list:
            run = out / f"{planner}-{seed}"
            summary = run / "summary.json"
            if not summary.exists():
                t0 = time.monotonic()
                subprocess.run(
                    [str(exe), "sim", "--config", args.config, "--planner", planner,
                     "--seed", str(seed), "--out", str(run)],
                    check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                )
                (run / "wall_s.txt").write_text(f"{time.monotonic() - t0:.2f}\n")
            s = json.loads(summary.read_text())
            wall = run / "wall_s.txt"
            s["wall_s"] = float(wall.read_text()) if wall.exists() else float("nan")
            results[(planner, seed)] = s
            print(f"{planner:9s} seed {seed:2d}: final Tr(P) {s['final']['trace']:8.3f} "
                  f"RMSE {s['final']['rmse']:.4f}  ({s['wall_s']:.1f} s)", flush=True)

    lines = [f"Config `{args.config}`, seeds {args.seeds}.", ""]
    lines.append("| seed | " + " | ".join(f"{p} Tr(P) | {p} RMSE" for p in planners) + " |")
    lines.append("|---" * (1 + 2 * len(planners)) + "|")
    for seed in seed_list:
        cells = []
        for p in planners:
            f = results[(p, seed)]["final"]
            cells += [f"{f['trace']:.3f}", f"{f['rmse']:.4f}"]
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Means over seeds (final, then time-averaged the paper's way: zero-order hold "
                 "on 0:0.1:budget s, averaged over time), with the paper's Table I:")
    lines.append("")
    lines.append("| planner | kind | Tr(P) | RMSE | WRMSE | MLL | WMLL | mission wall s |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for p in planners:
        runs = [results[(p, s)] for s in seed_list]
        wall = statistics.mean(r["wall_s"] for r in runs)
        for kind in ["final", "time_averaged"]:
            vals = [statistics.mean(r[kind][m] for r in runs) for m in METRICS]
            lines.append(f"| {p} | {kind.replace('_', '-')} | "
                         + " | ".join(f"{v:.4g}" for v in vals) + f" | {wall:.1f} |")
        if p in PAPER:
            lines.append(f"| {p} | paper Table I | "
                         + " | ".join(f"{v:.4g}" for v in PAPER[p]) + " | |")
    failures = []
    if "cmaes" in planners:
        for other, every in [("coverage", True), ("lattice", False)]:
            if other not in planners:
                continue
            for m in ["trace", "rmse"]:
                c = [results[("cmaes", s)]["final"][m] for s in seed_list]
                o = [results[(other, s)]["final"][m] for s in seed_list]
                if every:
                    bad = [s for s, a, b in zip(seed_list, c, o) if not a < b]
                    ok = not bad
                    what = (f"CMA-ES final {m} below {other} on every seed "
                            f"(below on {len(seed_list) - len(bad)} of {len(seed_list)}")
                    what += f"; fails on seeds {bad})" if bad else ")"
                else:
                    ok = statistics.mean(c) < statistics.mean(o)
                    what = (f"CMA-ES final {m} below {other} on average "
                            f"({statistics.mean(c):.4g} vs {statistics.mean(o):.4g})")
                lines.append("")
                lines.append(f"- [{'x' if ok else ' '}] {what}")
                if not ok:
                    failures.append(what)
        if "coverage" in planners:
            # Per seed, both final metrics at once: the rate a run of k seeds would need.
            both = [s for s in seed_list
                    if all(results[("cmaes", s)]["final"][m] < results[("coverage", s)]["final"][m]
                           for m in ["trace", "rmse"])]
            lines.append("")
            lines.append(f"CMA-ES below coverage in final Tr(P) and RMSE together on {len(both)} "
                         f"of {len(seed_list)} seeds.")
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if failures:
        print("FAILED: " + "; ".join(failures), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
