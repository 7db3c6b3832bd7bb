#!/usr/bin/env bash
# Soak test of the whole pipeline: a long realtime mission at a 10 Hz camera while a random
# process is SIGKILLed every few minutes; reports memory over time, disk, latency per hop,
# restarts and exactly-once delivery (see scripts/soak.py for the checks).
#
#   scripts/soak.sh                       # one hour, companion preset, a kill every 4 minutes
#   scripts/soak.sh --minutes 10 --speed 2 --kill-every 60
#   scripts/soak.sh --quick               # the short version the test suite runs
#
# Other arguments go to soak.py (--config, --camera-hz, --settle-s, --out, --seed, ...).
set -euo pipefail
cd "$(dirname "$0")/.."

profile=release
args=()
for a in "$@"; do
    case "$a" in
    --quick)
        # About a minute on the quick preset with the test build: three kills, 8 s apart.
        profile=debug
        args+=(--config configs/quick.toml --minutes 1 --speed 2 --kill-every 8
            --sample-every 1 --settle-s 20 --flat 0.25 --out target/soak-quick)
        ;;
    *) args+=("$a") ;;
    esac
done

if [ "$profile" = release ]; then
    cargo build --release --bin terrain-ipp >&2
else
    cargo build --bin terrain-ipp >&2
fi
exec python3 scripts/soak.py --binary "target/$profile/terrain-ipp" "${args[@]}"
