#!/usr/bin/env python3
"""Soak test: a long realtime mission through the whole pipeline while processes are killed.

Runs `terrain-ipp mission` in realtime on a config with a 10 Hz camera, SIGKILLs a random
pipeline process every --kill-every seconds (the launcher restarts it, it restores itself),
samples every process's RSS and PSS and the disk the mission uses, and at the end reports:

- memory over time (flat: the total at the end within --flat of the total after --settle-s);
- disk: the state folder (journals, checkpoints) and the run directory being staged;
- latency p50/p99/max per hop (from the run's summary.json);
- restarts, and whether every capture was fused and recorded exactly once
  (measurements.csv holds frames 0..N-1, each once and in one block, N = captures).

Writes OUT/soak.csv (samples), OUT/soak.json (the report) and prints a table. Exits 1 when a
check fails. Standard library only. Run it through scripts/soak.sh, which builds the binary.
"""

import argparse
import csv
import json
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROLES = ["ingest", "fusion", "planner", "executor", "recorder"]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--binary", required=True, help="the terrain-ipp binary")
    p.add_argument("--config", default="configs/companion.toml")
    p.add_argument("--minutes", type=float, default=60.0, help="wall time of the mission")
    p.add_argument("--speed", type=float, default=1.0, help="mission seconds per wall second")
    p.add_argument("--camera-hz", type=float, default=10.0)
    p.add_argument("--kill-every", type=float, default=240.0, help="seconds between kills")
    p.add_argument("--sample-every", type=float, default=5.0)
    p.add_argument("--settle-s", type=float, default=300.0,
                   help="memory after this long is the reference for flatness")
    p.add_argument("--flat", type=float, default=0.10, help="allowed memory growth (fraction)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="target/soak")
    return p.parse_args()


def soak_config(args, out: Path) -> Path:
    """The config with the soak's camera, budget, restarts and state root."""
    text = Path(args.config).read_text()
    budget = args.minutes * 60.0 * args.speed
    overrides = {
        "flight": {"budget_s": budget, "camera_rate_hz": args.camera_hz},
        # A plan may hold 15 s of captures, as many as at the paper's rate its ten do not.
        "planning": {"max_measurements": max(10, round(15 * args.camera_hz))},
        "pipeline": {"max_restarts": 10000, "state_root": str(out / "state-root")},
    }
    lines = text.splitlines()
    # Replace keys in their sections, or add them at the section's end.
    for section, keys in overrides.items():
        header = f"[{section}]"
        if header not in (l.strip() for l in lines):
            lines += ["", header]
        start = [i for i, l in enumerate(lines) if l.strip() == header][0]
        end = next((i for i in range(start + 1, len(lines))
                    if lines[i].strip().startswith("[")), len(lines))
        for key, value in keys.items():
            v = json.dumps(value)
            found = [i for i in range(start + 1, end)
                     if re.match(rf"\s*{key}\s*=", lines[i])]
            if found:
                lines[found[0]] = f"{key} = {v}"
            else:
                lines.insert(end, f"{key} = {v}")
                end += 1
    path = out / "soak.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def children(pid: int) -> dict:
    """Role -> pid of the launcher's pipeline processes."""
    found = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid != pid:
                continue
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if len(argv) > 2 and argv[1] == b"process":
            found[argv[2].decode()] = int(d.name)
    return found


def memory_kb(pid: int):
    """(RSS, PSS) of a process in kB, or None if it is gone."""
    try:
        rss = next(int(l.split()[1]) for l in open(f"/proc/{pid}/status")
                   if l.startswith("VmRSS:"))
        pss = next(int(l.split()[1]) for l in open(f"/proc/{pid}/smaps_rollup")
                   if l.startswith("Pss:"))
        return rss, pss
    except (OSError, StopIteration, ValueError):
        return None


def du(path: Path) -> int:
    """Bytes of the files below `path` (0 if it is gone)."""
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_blocks * 512
            except OSError:
                pass
    return total


def exactly_once(run: Path, frames: int):
    """Problems with measurements.csv: every frame 0..frames-1 once, in one block, in order."""
    problems = []
    seen = []
    with open(run / "measurements.csv", newline="") as f:
        for row in csv.DictReader(f):
            k = int(row["frame"])
            if not seen or seen[-1] != k:
                seen.append(k)
    if len(seen) != len(set(seen)):
        problems.append("a frame's rows appear in more than one block (fused or recorded twice)")
    if seen != sorted(seen):
        problems.append("frames out of order")
    missing = sorted(set(range(frames)) - set(seen))
    extra = sorted(set(seen) - set(range(frames)))
    if missing:
        problems.append(f"{len(missing)} captures never recorded (first {missing[:5]})")
    if extra:
        problems.append(f"frames beyond the captures: {extra[:5]}")
    return problems, len(seen)


def median_near(samples, t, half_width):
    vals = [s["total_pss_kb"] for s in samples if abs(s["t_s"] - t) <= half_width]
    return statistics.median(vals) if vals else None


def main():
    args = parse_args()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    run = out / "run"
    config = soak_config(args, out)
    cmd = [args.binary, "mission", "--config", str(config), "--clock", "realtime",
           "--speed", str(args.speed), "--seed", str(args.seed), "--out", str(run)]
    print("soak:", " ".join(cmd), flush=True)
    log_path = out / "mission.log"
    log = open(log_path, "w")
    mission = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    domain = {}

    def pump():
        for line in mission.stderr:
            log.write(line)
            m = re.search(r"started in domain (\S+)", line)
            if m:
                domain["name"] = m.group(1)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    rng = random.Random(args.seed)
    t0 = time.monotonic()
    samples, kills = [], []
    next_kill = args.kill_every
    limit = args.minutes * 60.0 + 600.0
    while mission.poll() is None:
        time.sleep(args.sample_every)
        t = time.monotonic() - t0
        procs = children(mission.pid)
        row = {"t_s": round(t, 1)}
        total_rss = total_pss = 0
        for role in ROLES:
            m = memory_kb(procs[role]) if role in procs else None
            row[f"{role}_rss_kb"], row[f"{role}_pss_kb"] = m if m else ("", "")
            if m:
                total_rss += m[0]
                total_pss += m[1]
        row["total_rss_kb"], row["total_pss_kb"] = total_rss, total_pss
        name = domain.get("name", "")
        row["state_bytes"] = du(out / "state-root" / name) if name else 0
        row["staging_bytes"] = du(out / f".run.partial-{name}") if name else 0
        if len(procs) == len(ROLES):
            samples.append(row)
        if t >= next_kill and t < args.minutes * 60.0 - 30.0 and procs:
            role = rng.choice(sorted(procs))
            try:
                os.kill(procs[role], signal.SIGKILL)
                kills.append({"t_s": round(t, 1), "role": role, "pid": procs[role]})
                print(f"soak: t = {t:7.1f} s  killed {role} (pid {procs[role]})", flush=True)
            except ProcessLookupError:
                pass
            next_kill += args.kill_every
        if t > limit:
            mission.send_signal(signal.SIGINT)
            print("soak: the mission overran its budget by 10 minutes; interrupted", flush=True)
            limit = float("inf")
    reader.join(timeout=10)
    log.close()
    failures = []
    if mission.returncode != 0:
        failures.append(f"the mission failed (exit {mission.returncode}); see {log_path}")

    with open(out / "soak.csv", "w", newline="") as f:
        if samples:
            w = csv.DictWriter(f, fieldnames=list(samples[0]))
            w.writeheader()
            w.writerows(samples)

    report = {"command": cmd, "kills": kills, "samples": len(samples)}
    if samples:
        end_t = samples[-1]["t_s"]
        settle = min(args.settle_s, end_t / 2)
        # Medians over a minute either side (less on short runs): the planner's heap rises
        # and falls with every plan, and a killed process restarts small.
        window = max(3 * args.sample_every, min(60.0, settle / 2))
        ref = median_near(samples, settle, window)
        end = median_near(samples, end_t - window, window)
        growth = (end - ref) / ref if ref else None
        report["memory"] = {
            "pss_after_settle_mb": ref / 1024 if ref else None,
            "pss_at_end_mb": end / 1024 if end else None,
            "pss_peak_mb": max(s["total_pss_kb"] for s in samples) / 1024,
            "rss_peak_mb": max(s["total_rss_kb"] for s in samples) / 1024,
            "growth": growth,
            "settle_s": settle,
        }
        if growth is None or growth > args.flat:
            failures.append(f"memory grew by {growth:.1%} (allowed {args.flat:.0%})")
        report["disk"] = {
            "state_max_mb": max(s["state_bytes"] for s in samples) / 1e6,
            "state_end_mb": samples[-1]["state_bytes"] / 1e6,
            "staging_end_mb": samples[-1]["staging_bytes"] / 1e6,
        }
    if (run / "summary.json").exists():
        summary = json.loads((run / "summary.json").read_text())
        # The executor's count of captures (DONE), not what was recorded.
        captures = summary["pipeline"]["captures"]
        problems, recorded = exactly_once(run, captures)
        if summary["frames"] != recorded:
            problems.append(f"summary.json counts {summary['frames']} frames, "
                            f"measurements.csv {recorded}")
        restarts = summary.get("supervision", {}).get("restarts", {})
        report.update({
            "frames": captures,
            "frames_recorded": recorded,
            "exactly_once": not problems,
            "exactly_once_problems": problems,
            "restarts": restarts,
            "duplicates_dropped_by_fusion":
                summary["pipeline"]["duplicate_batches_dropped_by_fusion"],
            "latency_ms": summary.get("latency_ms"),
            "run_dir_mb": du(run) / 1e6,
            "mission_time_s": summary.get("mission_time_s"),
        })
        failures += problems
        if sum(restarts.values()) < len(kills):
            failures.append(f"{len(kills)} kills but {sum(restarts.values())} restarts")
    elif not failures:
        failures.append("no run directory was written")
    report["failures"] = failures
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    print_report(report)
    return 1 if failures else 0


def print_report(r):
    print("\n## Soak")
    m, d = r.get("memory", {}), r.get("disk", {})
    fmt = lambda v, unit="": "-" if v is None else f"{v:.1f}{unit}"
    print(f"samples {r['samples']}, kills {len(r['kills'])}: "
          + ", ".join(f"{k['role']}@{k['t_s']:.0f}s" for k in r["kills"]))
    if m:
        print(f"PSS (all processes): {fmt(m['pss_after_settle_mb'], ' MB')} after "
              f"{m['settle_s']:.0f} s, {fmt(m['pss_at_end_mb'], ' MB')} at the end "
              f"({m['growth']:+.1%}); peak PSS {fmt(m['pss_peak_mb'], ' MB')}, "
              f"peak RSS {fmt(m['rss_peak_mb'], ' MB')}")
    if d:
        print(f"disk: state folder max {d['state_max_mb']:.1f} MB (end {d['state_end_mb']:.1f} MB),"
              f" run directory staged {d['staging_end_mb']:.1f} MB,"
              f" written {fmt(r.get('run_dir_mb'), ' MB')}")
    if "frames" in r:
        print(f"frames: {r['frames']} captured, {r['frames_recorded']} recorded; exactly once: "
              f"{r['exactly_once']}; restarts {r['restarts']}; duplicates dropped by fusion "
              f"{r['duplicates_dropped_by_fusion']}")
        print("| hop | p50 ms | p99 ms | max ms | n |\n|---|---|---|---|---|")
        for hop, h in (r["latency_ms"] or {}).items():
            print(f"| {hop} | {fmt(h['p50'])} | {fmt(h['p99'])} | {fmt(h['max'])} | {h['count']} |")
    for f in r["failures"]:
        print("FAILED:", f)
    if not r["failures"]:
        print("soak: all checks passed")


if __name__ == "__main__":
    sys.exit(main())
