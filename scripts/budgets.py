#!/usr/bin/env python3
"""Companion-computer budgets of the pipeline, measured (docs/PERFORMANCE.md).

Run from the repository root:

    python3 scripts/budgets.py                      # configs/companion.toml, release build
    python3 scripts/budgets.py --config my.toml
    python3 scripts/budgets.py --quick --bin-dir target/debug --no-build   # what the suite runs

It flies a lockstep mission, sampling every pipeline process's PSS (/proc/PID/smaps_rollup,
shared pages split among the processes that map them) every --interval seconds, and the shared
memory of the mission's iceoryx2 domain (/dev/shm files: size reserved, blocks resident). Then
it starts a realtime mission whose MAVLink executor waits for a vehicle that never answers and
measures each process's CPU (utime + stime) over --idle-s seconds while nothing arrives. It
prints a table and exits 1 when a budget is exceeded (not in --quick mode, which checks only
that every figure was measured), 2 when a figure could not be measured.
"""

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

BUDGET_PSS_MB = 300.0
BUDGET_SHM_MB = 200.0
BUDGET_IDLE_CPU_PCT = 1.0
ROLES = ["ingest", "fusion", "planner", "executor", "recorder"]
BINARIES = [
    "terrain-ipp",
    "terrain-ingest",
    "terrain-fusion",
    "terrain-planner",
    "terrain-executor",
    "terrain-recorder",
    "terrain-coverage-planner",
]
MB = 1e6


class Unmeasured(Exception):
    """A figure the script could not take (exit status 2)."""


def read(path):
    try:
        with open(path, "rb") as f:
            return f.read().decode("utf-8", "replace")
    except OSError:
        return None


def stat_fields(pid):
    """Fields of /proc/PID/stat after the command name (which may hold spaces)."""
    text = read(f"/proc/{pid}/stat")
    if text is None:
        return None
    return text[text.rindex(")") + 2 :].split()


def children(pid):
    """The pipeline processes of a launcher: pid -> role (`terrain-ipp process ROLE`)."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        fields = stat_fields(entry)
        if fields is None or int(fields[1]) != pid:
            continue
        argv = (read(f"/proc/{entry}/cmdline") or "").split("\0")
        if len(argv) > 2 and argv[1] == "process":
            out[int(entry)] = argv[2]
        elif argv and argv[0]:
            out[int(entry)] = os.path.basename(argv[0])
    return out


def pss_bytes(pid):
    text = read(f"/proc/{pid}/smaps_rollup")
    if text is None:
        return None
    for line in text.splitlines():
        if line.startswith("Pss:"):
            return int(line.split()[1]) * 1024
    return None


def cpu_seconds(pid):
    fields = stat_fields(pid)
    if fields is None:
        return None
    # utime and stime are fields 14 and 15 of stat(5), 12 and 13 after the name.
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def shm_bytes(domain_prefix):
    """(reserved, resident) bytes of the domain's files in /dev/shm."""
    size = blocks = 0
    try:
        entries = list(os.scandir("/dev/shm"))
    except OSError:
        return 0, 0
    for e in entries:
        if not e.name.startswith(domain_prefix):
            continue
        try:
            st = e.stat(follow_symlinks=False)
        except OSError:
            continue
        size += st.st_size
        blocks += st.st_blocks * 512
    return size, blocks


def launch(binary, args, log):
    return subprocess.Popen(
        [binary, "mission", "--log-level", "warn"] + args,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
    )


def stop(proc, timeout_s=90.0):
    """SIGINT (the mission ends and writes its run), then SIGKILL after the timeout."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def peaks(binary, config, work, interval_s, trace=None):
    """Lockstep mission: peak of the summed PSS (and each process's share at that moment), each
    process's own peak, shared memory peaks; every sample to `trace` (CSV) if given."""
    log_path = os.path.join(work, "lockstep.log")
    with open(log_path, "wb") as log:
        proc = launch(binary, ["--config", config, "--out", os.path.join(work, "run")], log)
        prefix = f"tipp{proc.pid}x"
        per_role = {}
        at_peak = {}
        total_peak = 0
        shm_peak = [0, 0]
        t0 = time.monotonic()
        out = open(trace, "w") if trace else None
        if out:
            out.write("t_s,total_mb,shm_resident_mb," + ",".join(f"{r}_mb" for r in ["launcher"] + ROLES) + "\n")
        while proc.poll() is None:
            procs = children(proc.pid)
            procs[proc.pid] = "launcher"
            total = 0
            now = {}
            for pid, role in procs.items():
                b = pss_bytes(pid)
                if b is None:
                    continue
                total += b
                now[role] = now.get(role, 0) + b
                per_role[role] = max(per_role.get(role, 0), b)
            if total > total_peak:
                total_peak, at_peak = total, now
            size, resident = shm_bytes(prefix)
            shm_peak = [max(shm_peak[0], size), max(shm_peak[1], resident)]
            if out:
                cols = [now.get(r, 0) / MB for r in ["launcher"] + ROLES]
                out.write(f"{time.monotonic() - t0:.2f},{total / MB:.1f},{resident / MB:.1f},"
                          + ",".join(f"{c:.1f}" for c in cols) + "\n")
            time.sleep(interval_s)
        if out:
            out.close()
        if proc.returncode != 0:
            raise Unmeasured(f"the lockstep mission failed ({proc.returncode}); see {log_path}")
    missing = [r for r in ROLES if r not in per_role]
    if missing:
        raise Unmeasured(f"no PSS sample of {missing} (the mission ended too fast to sample?)")
    return total_peak, per_role, at_peak, shm_peak


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def idle_cpu(binary, config, work, idle_s, settle_timeout_s):
    """Realtime mission waiting for a vehicle that never answers: each process's CPU share."""
    url = f"udpin:127.0.0.1:{free_udp_port()}"
    log_path = os.path.join(work, "idle.log")
    with open(log_path, "wb") as log:
        proc = launch(
            binary,
            ["--config", config, "--clock", "realtime", "--mavlink", url,
             "--out", os.path.join(work, "idle")],
            log,
        )
        try:
            # Up once every process runs and has stopped working: fusion has built and
            # published its prior, the rest have connected (one second of each under 5 %).
            t0 = time.monotonic()
            while True:
                if proc.poll() is not None:
                    raise Unmeasured(f"the idle mission ended ({proc.returncode}); see {log_path}")
                if time.monotonic() - t0 > settle_timeout_s:
                    raise Unmeasured(f"the idle mission did not settle in {settle_timeout_s} s")
                procs = {p: r for p, r in children(proc.pid).items() if r in ROLES}
                if len(set(procs.values())) == len(ROLES):
                    before = {p: cpu_seconds(p) for p in procs}
                    time.sleep(1.0)
                    after = {p: cpu_seconds(p) for p in procs}
                    if all(
                        before[p] is not None and after[p] is not None and after[p] - before[p] < 0.05
                        for p in procs
                    ):
                        break
                else:
                    time.sleep(0.2)
            procs[proc.pid] = "launcher"
            before = {p: cpu_seconds(p) for p in procs}
            t_start = time.monotonic()
            time.sleep(idle_s)
            after = {p: cpu_seconds(p) for p in procs}
            wall = time.monotonic() - t_start
        finally:
            stop(proc)
    shares = {}
    for pid, role in procs.items():
        if before[pid] is None or after[pid] is None:
            raise Unmeasured(f"the {role} process ended during the idle window; see {log_path}")
        shares[role] = 100.0 * (after[pid] - before[pid]) / wall
    return shares


def sizes(bin_dir):
    out = {}
    for name in BINARIES:
        path = os.path.join(bin_dir, name)
        if os.path.isfile(path):
            out[name] = os.path.getsize(path)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None, help="default: configs/companion.toml")
    ap.add_argument("--bin-dir", default="target/release")
    ap.add_argument("--no-build", action="store_true", help="do not run cargo build --release")
    ap.add_argument("--interval", type=float, default=0.1, help="PSS sampling period, s")
    ap.add_argument("--idle-s", type=float, default=10.0, help="idle CPU window, s")
    ap.add_argument("--trace", help="write every PSS sample of the lockstep mission to this CSV")
    ap.add_argument("--no-idle", action="store_true", help="skip the idle CPU measurement")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="configs/quick.toml, a 3 s idle window, budgets reported but not enforced",
    )
    args = ap.parse_args()
    config = args.config or ("configs/quick.toml" if args.quick else "configs/companion.toml")
    idle_s = 3.0 if args.quick else args.idle_s
    if not os.path.isfile(config):
        print(f"budgets: --config {config}: no such file (run from the repository root)", file=sys.stderr)
        return 2
    if not args.no_build:
        subprocess.run(["cargo", "build", "--release", "--workspace", "--bins"], check=True)
    binary = os.path.join(args.bin_dir, "terrain-ipp")
    if not os.path.isfile(binary):
        print(f"budgets: {binary}: not built", file=sys.stderr)
        return 2
    work = tempfile.mkdtemp(prefix="terrain-budgets-")
    try:
        total, per_role, at_peak, (shm_size, shm_resident) = peaks(
            binary, config, work, args.interval, args.trace
        )
        cpu = {} if args.no_idle else idle_cpu(binary, config, work, idle_s, settle_timeout_s=300.0)
    except Unmeasured as e:
        print(f"budgets: {e}", file=sys.stderr)
        print(f"budgets: logs kept in {work}", file=sys.stderr)
        return 2
    shutil.rmtree(work, ignore_errors=True)

    rows = []  # (what, figure, budget, ok)
    rows.append(("PSS peak, whole pipeline", f"{total / MB:.1f} MB", f"<= {BUDGET_PSS_MB:.0f} MB",
                 total / MB <= BUDGET_PSS_MB))
    for role in ["launcher"] + ROLES:
        if role in per_role:
            rows.append((f"  PSS peak, {role}", f"{per_role[role] / MB:.1f} MB",
                         f"at the total's: {at_peak.get(role, 0) / MB:.1f} MB", True))
    rows.append(("shared memory reserved", f"{shm_size / MB:.1f} MB", f"<= {BUDGET_SHM_MB:.0f} MB",
                 shm_size / MB <= BUDGET_SHM_MB))
    rows.append(("shared memory resident", f"{shm_resident / MB:.1f} MB", "", True))
    for role in ROLES + ["launcher"]:
        if role in cpu:
            budget = BUDGET_IDLE_CPU_PCT
            rows.append((f"idle CPU, {role}", f"{cpu[role]:.2f} %", f"<= {budget:.0f} %",
                         cpu[role] <= budget))
    for name, b in sizes(args.bin_dir).items():
        rows.append((f"binary {name}", f"{b / MB:.1f} MB", "", True))

    print(f"budgets of {config} ({'quick: not enforced' if args.quick else 'enforced'})")
    width = max(len(r[0]) for r in rows)
    for what, figure, budget, ok in rows:
        mark = "" if ok else "  EXCEEDED"
        print(f"{what:<{width}}  {figure:>10}  {budget:<10}{mark}")
    exceeded = [r[0].strip() for r in rows if not r[3]]
    if exceeded and not args.quick:
        print(f"budgets: exceeded: {', '.join(exceeded)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
