#!/usr/bin/env python3
"""Our fusion update, objective and replan against the numpy peer, timed in one run.

The Rust half (`cargo run --release --example peer_bench`) times ours on the paper prior and
writes the same inputs: the covariance, one 15 x 15 capture at 8.66 m (m = 225) and two sets
of eight feasible paper plans as their captures: random ones, and "long" ones that capture at
least 4 times, as the plan a paper replan at the start returns. numpy, from the project's virtual environment, then
times on those inputs, on 1 and 2 BLAS threads:

- the dense textbook update (explicit H: K = P H^T S^-1, P - K H P);
- the gathered update (P H^T from P's columns, S by a second gather, P - G S^-1 G^T);
- the naive objective: copy P, fuse each capture of a plan with the gathered update, sum the
  variance drop over the interesting cells (checked against ours to 1e-9).

It prints every time and the ratios. Usage:

    scripts/bench_vs_numpy.py [--side 40] [--repeats 5] [--json OUT]

`--side 80` runs the 6400-cell map. Machines are shared and noisy: each figure is the minimum of
its repeats, and only ratios within one run are meant to be compared.
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
VENV_PYTHON = ROOT / ".venv" / "bin" / "python3"


def in_project_venv():
    return pathlib.Path(sys.prefix).resolve() == (ROOT / ".venv").resolve()


def best(fn, repeats):
    times = []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def numpy_worker(inputs_dir, repeats):
    """Runs in a child whose BLAS thread count was set before numpy loaded."""
    import numpy as np

    d = pathlib.Path(inputs_dir)
    P0 = np.load(d / "cov.npy")
    inputs = json.loads((d / "inputs.json").read_text())
    n = P0.shape[0]

    def gather_form(blocks):
        cells = np.concatenate([np.asarray(b["cells"], dtype=np.intp) for b in blocks])
        sizes = np.array([len(b["cells"]) for b in blocks], dtype=float)
        starts = np.concatenate([[0], np.cumsum(sizes[:-1])]).astype(np.intp)
        var = np.array([b["variance"] for b in blocks])
        return cells, sizes, starts, var

    capture = gather_form(inputs["capture"])
    plan_sets = [[[gather_form(c) for c in plan] for plan in plans] for plans in inputs["plan_sets"]]
    interesting = np.asarray(inputs["interesting"], dtype=np.intp)
    rng = np.random.default_rng(7)
    z = rng.random(len(capture[1]))
    mu0 = np.full(n, 0.5)

    def gathered(P, form, mu=None):
        cells, sizes, starts, var = form
        G = np.add.reduceat(P[:, cells], starts, axis=1) / sizes
        S = np.add.reduceat(G[cells, :], starts, axis=0) / sizes[:, None]
        S[np.diag_indices_from(S)] += var
        K = np.linalg.solve(S, G.T)  # S^-1 G^T, m x n
        if mu is not None:
            hmu = np.add.reduceat(mu[cells], starts) / sizes
            mu += K.T @ (z - hmu)
        P -= G @ K
        return P

    def textbook(P, form, mu):
        cells, sizes, starts, var = form
        m = len(sizes)
        H = np.zeros((m, n))
        for j in range(m):
            c = cells[starts[j] : starts[j] + int(sizes[j])]
            H[j, c] = 1.0 / sizes[j]
        G = P @ H.T
        S = H @ G + np.diag(var)
        K = G @ np.linalg.inv(S)
        mu = mu + K @ (z - H @ mu)
        return P - K @ (H @ P), mu

    def naive_objective(plan):
        P = P0.copy()
        for form in plan:
            gathered(P, form)
        return float(np.sum(np.diag(P0)[interesting] - np.diag(P)[interesting]))

    # The peer computes what we compute: its update matches the textbook one, and its plan
    # gains match ours.
    Pg = gathered(P0.copy(), capture, mu0.copy())
    Pt, _ = textbook(P0, capture, mu0)
    update_diff = float(np.max(np.abs(Pg - Pt)))
    gain_rel = max(
        abs(naive_objective(p) - w) / abs(w)
        for plans, want in zip(plan_sets, inputs["plan_gains"])
        for p, w in zip(plans, want)
    )

    out = {
        "textbook_update_s": best(lambda: textbook(P0, capture, mu0), repeats),
        "gathered_update_s": best(lambda: gathered(P0.copy(), capture, mu0.copy()), repeats),
        # The copy of P belongs to the peer's objective (our naive objective copies too).
        "naive_objective_per_plan_s": [
            best(lambda: [naive_objective(p) for p in plans], max(repeats // 2, 1)) / len(plans)
            for plans in plan_sets
        ],
        "update_vs_textbook_max_abs": update_diff,
        "plan_gain_rel_error": gain_rel,
        "numpy": np.__version__,
    }
    print(json.dumps(out))


def run_numpy(inputs_dir, threads, repeats):
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(threads)
    out = subprocess.run(
        [sys.executable, __file__, "--numpy-worker", str(inputs_dir), "--repeats", str(repeats)],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--side", type=int, default=40, help="map side in cells (40: the paper's 1600)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", help="also write every figure to this file")
    ap.add_argument("--numpy-worker", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.numpy_worker:
        numpy_worker(a.numpy_worker, a.repeats)
        return
    if not in_project_venv():
        if not VENV_PYTHON.exists():
            sys.exit(
                "bench_vs_numpy: no project virtual environment: run scripts/test.sh once, or\n"
                "  python3 -m venv .venv && .venv/bin/pip install -r python/requirements.txt"
            )
        os.execv(str(VENV_PYTHON), [str(VENV_PYTHON), __file__, *sys.argv[1:]])

    with tempfile.TemporaryDirectory(prefix="terrain-peer-") as tmp:
        cargo = subprocess.run(
            ["cargo", "run", "--quiet", "--release", "--example", "peer_bench", "--",
             "--out", tmp, "--side", str(a.side), "--repeats", str(a.repeats)],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        )
        ours = json.loads(cargo.stdout.strip().splitlines()[-1])
        peer = {t: run_numpy(tmp, t, a.repeats) for t in (1, 2)}

    n = ours["cells"]
    fu = ours["fusion_update"]
    rnd, full = ours["objective_random_plans"], ours["objective_long_plans"]
    rows = [
        ("fusion update, 1 thread: ours", fu["t1"]["min_s"]),
        ("fusion update, 2 threads: ours", fu["t2"]["min_s"]),
        ("numpy gathered update, 1 thread", peer[1]["gathered_update_s"]),
        ("numpy gathered update, 2 threads", peer[2]["gathered_update_s"]),
        ("numpy textbook update, 1 thread", peer[1]["textbook_update_s"]),
        ("numpy textbook update, 2 threads", peer[2]["textbook_update_s"]),
    ]
    for k, (name, o) in enumerate([("random", rnd), ("long", full)]):
        c = f"{name} plans, {o['captures_per_plan']:.1f} captures"
        rows += [
            (f"objective per plan, ours fast ({c})", o["fast_per_plan"]["min_s"]),
            (f"objective per plan, ours naive ({c})", o["naive_per_plan"]["min_s"]),
            (f"numpy naive objective, 1 thread ({c})", peer[1]["naive_objective_per_plan_s"][k]),
            (f"numpy naive objective, 2 threads ({c})", peer[2]["naive_objective_per_plan_s"][k]),
        ]
    rows.append(("paper replan, ours (2 threads)", ours["replan_2_threads"]["min_s"]))
    print(f"n = {n}, capture m = {ours['capture_measurements']}, numpy {peer[1]['numpy']}, "
          f"objective precision {ours['precision']}")
    for label, s in rows:
        print(f"  {label:<62} {s * 1e3:10.2f} ms")
    ratios = {
        "numpy gathered / ours, fusion 1 thread": peer[1]["gathered_update_s"] / fu["t1"]["min_s"],
        "numpy gathered / ours, fusion 2 threads": peer[2]["gathered_update_s"] / fu["t2"]["min_s"],
        "numpy textbook / ours, fusion 1 thread": peer[1]["textbook_update_s"] / fu["t1"]["min_s"],
        "numpy naive / ours fast objective, long plans, 1 thread":
            peer[1]["naive_objective_per_plan_s"][1] / full["fast_per_plan"]["min_s"],
        "paper replan in numpy naive evaluations of long plans (2 threads)":
            ours["replan_2_threads"]["min_s"] / peer[2]["naive_objective_per_plan_s"][1],
    }
    print("ratios:")
    for label, r in ratios.items():
        print(f"  {label:<66} {r:8.2f}")
    print(f"checks: numpy gathered vs textbook max |dP| {peer[1]['update_vs_textbook_max_abs']:.2e}; "
          f"plan gains vs ours max relative error {peer[1]['plan_gain_rel_error']:.2e}")
    bad = peer[1]["plan_gain_rel_error"] > 1e-9 or peer[1]["update_vs_textbook_max_abs"] > 1e-9
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps({"ours": ours, "numpy": peer, "ratios": ratios}, indent=1))
    if bad:
        sys.exit("bench_vs_numpy: the peer and ours disagree (see checks above)")


if __name__ == "__main__":
    main()
