#!/usr/bin/env python3
"""A misbehaving peer: answers a plan request with a malformed plan, to show that the executor
refuses it, naming the field, and that the mission goes on.

    .venv/bin/python3 python/examples/bad_plans.py --domain D --kind nan|version|too-many

nan: a NaN waypoint; version: another contract version; too-many: a header announcing more
waypoints than the payload holds. It answers plan requests from plan 1 on (in lockstep the real
planner first waits for the last plan's frames to be fused, so this answer usually comes first)
until the executor restarts (it refused a plan), and exits 1 if the mission finishes first.
"""

import argparse
import ctypes
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import iceoryx2 as iox2  # noqa: E402

from terrain_ipp import contract as c  # noqa: E402
from terrain_ipp.bus import node, open_service  # noqa: E402

COEFFS = 12


def plan_values(start, kind):
    """One straight segment from `start`, 4 m east over 2 s, as the executor reads a plan:
    waypoints, durations, then per axis the coefficients in normalised time."""
    end = [start[0] + 4.0, start[1], start[2]]
    values = list(start) + end + [2.0]
    for axis in range(3):
        values += [start[axis], end[axis] - start[axis]] + [0.0] * (COEFFS - 2)
    if kind == "nan":
        values[3] = float("nan")
    return values


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", required=True, help="the mission's domain; `-`: the first stdin line")
    p.add_argument("--kind", required=True, choices=("nan", "version", "too-many"))
    args = p.parse_args()
    domain = sys.stdin.readline().strip() if args.domain == "-" else args.domain
    if not domain:
        print("bad_plans: --domain -: stdin closed before a domain was given", file=sys.stderr)
        return 1
    n = node(domain, f"bad-plans-{os.getpid()}")
    requests = open_service(n, "plan_request", c.PlanRequest).subscriber_builder().create()
    plans = open_service(n, "plan", iox2.Slice[ctypes.c_double], c.PlanHeader)
    published = plans.subscriber_builder().create()
    status = open_service(n, "status", c.StatusEvent).subscriber_builder().create()
    publisher = plans.publisher_builder().initial_max_slice_len(64).create()
    planned = set()  # plans the real planner has sent
    tried = set()  # plans this process answered
    while True:
        try:
            n.wait(iox2.Duration.from_millis(1))
        except iox2.NodeWaitFailure:
            return 1
        while (sample := published.receive()) is not None:
            planned.add(sample.user_header().contents.plan)
        while (sample := status.receive()) is not None:
            e = sample.payload().contents
            if e.kind == c.STATUS.STARTED and e.role == c.ROLE.executor and e.incarnation > 0 and tried:
                print(f"bad_plans: the executor restarted after the {args.kind} plan", flush=True)
                return 0
            if e.kind == c.STATUS.FINISHED:
                print(f"bad_plans: the mission finished; plans tried {sorted(tried)}", flush=True)
                return 1
        while (sample := requests.receive()) is not None:
            index = sample.payload().contents.plan
            # Plan 0 is planned on the prior at once; a plan the planner sent first is taken.
            if index == 0 or index in planned or index in tried:
                continue
            send(publisher, sample.payload().contents, args.kind)
            tried.add(index)
            print(f"bad_plans: sent a {args.kind} plan {index}", flush=True)


def send(publisher, request, kind):
    values = plan_values(list(request.start), kind)
    out = publisher.loan_slice_uninit(len(values))
    h = out.user_header().contents
    h.contract = c.CONTRACT_VERSION - 1 if kind == "version" else c.CONTRACT_VERSION
    h.plan = request.plan
    h.waypoints = 1000 if kind == "too-many" else 2
    h.segments, h.coeffs, h.derivative = 1, COEFFS, 2
    (ctypes.c_double * len(values)).from_address(out.payload().as_ptr())[:] = values
    out.assume_init().send()


if __name__ == "__main__":
    sys.exit(main())
