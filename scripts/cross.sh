#!/usr/bin/env bash
# aarch64 (Jetson, Raspberry Pi 4/5 and other 64-bit ARM companion computers), built on an x86-64
# Debian or Ubuntu machine and tested there under qemu-user:
#   1. installs the cross toolchain, qemu-user and the rustup target (once; quick when present);
#   2. builds the workspace's release binaries for aarch64-unknown-linux-gnu (and for x86-64);
#   3. runs under qemu the lockstep mission test (a full pipeline mission per planner, equal to
#      `sim` bit for bit) and the crash-recovery tests (tests/recovery.rs);
#   4. flies `sim` on configs/quick.toml on both architectures and compares the maps (2e-14);
#   5. prints the binary sizes, stripped and not.
# With CI=true (.ci/run, after scripts/test.sh) the aarch64 build uses the release profile
# without LTO and with parallel codegen, the x86-64 reference is the debug build already made,
# and only aarch64 sizes are printed. docs/DEPLOYMENT.md (On a companion computer) says what runs where.
set -euo pipefail
cd "$(dirname "$0")/.."

target=aarch64-unknown-linux-gnu
sysroot=/usr/aarch64-linux-gnu
binfmt=/proc/sys/fs/binfmt_misc
# The ELF header of an aarch64 executable (64-bit, little-endian, e_machine 0xb7), as the
# kernel's binfmt_misc matches it; the mask ignores the OS ABI byte and the ET_EXEC/ET_DYN bit.
magic='\x7fELF\x02\x01\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x02\x00\xb7\x00'
mask='\xff\xff\xff\xff\xff\xff\xff\x00\xff\xff\xff\xff\xff\xff\xff\xff\xfe\xff\xff\xff'
entry=terrain-ipp-aarch64

say() { echo "cross.sh: $*" >&2; }
t_start=$SECONDS
step() { say "[$((SECONDS - t_start)) s] $*"; }

# 1. Tools. Debian names: the C cross compiler (the `psm` crate compiles C, and it links), the
# aarch64 C library to link against and to run with, qemu-user for qemu-aarch64.
packages=(gcc-aarch64-linux-gnu libc6-dev-arm64-cross qemu-user python3-venv)
missing=()
for p in "${packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null 2>&1; then
        say "missing Debian packages: ${missing[*]}; install them (as root: apt-get install ${missing[*]}) and run again"
        exit 1
    fi
    step "installing ${missing[*]} with apt-get"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq </dev/null >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" </dev/null >&2
fi
rustup target list --installed | grep -qx "$target" || rustup target add "$target"

export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L $sysroot"
# The dynamic loader and libc of every aarch64 process, also those started through binfmt_misc.
export QEMU_LD_PREFIX=$sysroot

# The launcher starts its pipeline processes by executing itself, an aarch64 file: the kernel
# hands it to qemu only if binfmt_misc knows the format. Registered here if no enabled entry
# matches it, and removed again at exit (the machine is left as it was found).
aarch64_registered() {
    local f
    for f in "$binfmt"/*; do
        [ -f "$f" ] && [ "$(basename "$f")" != status ] && [ "$(basename "$f")" != register ] || continue
        grep -qx enabled "$f" && grep -q '^magic 7f454c460201010000000000000000000200b700' "$f" && return 0
    done
    return 1
}
if [ ! -e "$binfmt/register" ]; then
    if [ "$(id -u)" -eq 0 ]; then
        mount -t binfmt_misc binfmt_misc "$binfmt" || true
    fi
fi
if [ ! -e "$binfmt/register" ]; then
    say "binfmt_misc is not mounted at $binfmt and cannot be mounted here (it needs root, and"
    say "a container needs --privileged): the pipeline cannot start its aarch64 processes under qemu"
    exit 1
fi
if ! aarch64_registered; then
    if [ "$(id -u)" -ne 0 ]; then
        say "no binfmt_misc entry for aarch64 executables; as root: apt-get install qemu-user-binfmt, or run this script as root"
        exit 1
    fi
    step "registering qemu-aarch64 with binfmt_misc as $entry (removed at exit)"
    # F: the kernel opens qemu-aarch64 now, so it is found from any mount namespace.
    echo ":$entry:M::$magic:$mask:/usr/bin/qemu-aarch64:F" >"$binfmt/register"
    trap 'echo -1 >"$binfmt/$entry" 2>/dev/null || true' EXIT
fi

# 2. Builds. Users get the release profile (thin LTO, one codegen unit), as they deploy it.
if [ "${CI:-}" = true ]; then
    # Tests and sim in the release profile without LTO and with parallel codegen. The same
    # code as the shipped binary, optimised the same way; only cross-crate inlining differs.
    export CARGO_PROFILE_RELEASE_LTO=false CARGO_PROFILE_RELEASE_CODEGEN_UNITS=16
fi
step "building the release binaries for $target"
cargo build --release --workspace --bins --target "$target"
if [ "${CI:-}" = true ]; then
    # The x86-64 reference for step 4 is the debug build scripts/test.sh made before (the
    # maths crates are optimised there too, and no profile changes a float result); a second
    # release build would cost CI more than the aarch64 one. The same command as test.sh's, so
    # the same features: a no-op after it.
    x86=target/debug
    cargo test --workspace --no-run
else
    x86=target/release
    step "building the release binaries for x86-64"
    cargo build --release --workspace --bins
fi

# 3. Tests under qemu: the test binaries and every process they start are aarch64.
step "testing under qemu-aarch64: tests/mission_cli.rs (lockstep missions) and tests/recovery.rs"
cargo test --release --target "$target" -p terrain-ipp --test mission_cli -- --exact \
    lockstep_mission_equals_sim_and_leaves_no_shared_memory
cargo test --release --target "$target" -p terrain-ipp --test recovery

# 4. The same mission in one process on both architectures: the maps agree to rounding (faer
# picks other SIMD kernels and the C libraries' exp differ, so sums round differently). On
# configs/quick.toml the mean (values near 1) differed by 6.9e-15 and the covariance by 3.2e-15
# against an AVX-512 x86-64 (debug and release x86 builds agree bit for bit); 2e-14 is about
# 90 ulps of 1, three times that.
step "sim on configs/quick.toml: aarch64 against x86-64"
cmp_dir=target/cross-sim
rm -rf "$cmp_dir"
mkdir -p "$cmp_dir"
"$x86/terrain-ipp" sim --config configs/quick.toml --out "$cmp_dir/x86_64" 2>/dev/null
"target/$target/release/terrain-ipp" sim --config configs/quick.toml --out "$cmp_dir/aarch64" 2>/dev/null
venv=.venv
if ! "$venv/bin/python3" -c 'import numpy' 2>/dev/null; then
    step "creating $venv with numpy (as scripts/test.sh does)"
    "$venv/bin/python3" -c "" 2>/dev/null || python3 -m venv "$venv"
    "$venv/bin/python3" -m pip install --quiet --disable-pip-version-check --no-input numpy </dev/null
fi
"$venv/bin/python3" - "$cmp_dir/x86_64" "$cmp_dir/aarch64" <<'EOF'
import sys
import numpy as np
a, b = sys.argv[1], sys.argv[2]
worst = 0.0
for f in ("map_mean.npy", "map_cov.npy"):
    x, y = np.load(f"{a}/{f}"), np.load(f"{b}/{f}")
    if x.shape != y.shape:
        sys.exit(f"{f}: shape {x.shape} on x86-64, {y.shape} on aarch64")
    d = float(np.max(np.abs(x - y)))
    print(f"{f}: largest difference x86-64 - aarch64 {d:.3e}")
    worst = max(worst, d)
if not worst <= 2e-14:
    sys.exit(f"the aarch64 map differs from the x86-64 map by {worst:.3e} > 2e-14")
EOF

# 5. Sizes. Stripped copies are made beside the build, the binaries themselves are untouched.
step "binary sizes (bytes)"
bins=$(find "target/$target/release" -maxdepth 1 -type f -executable -name 'terrain-*' -printf '%f\n' | sort)
strip_dir=target/cross-strip
mkdir -p "$strip_dir"
size() {
    "$1" -o "$strip_dir/$3" "$2"
    printf ' %12s %12s' "$(stat -c %s "$2")" "$(stat -c %s "$strip_dir/$3")"
}
if [ "${CI:-}" = true ]; then
    say "CI=true: aarch64 only, release profile without LTO; run without CI=true for the shipped profile"
    printf '%-26s %12s %12s\n' binary aarch64 stripped
else
    printf '%-26s %12s %12s %12s %12s\n' binary x86-64 stripped aarch64 stripped
fi
for b in $bins; do
    printf '%-26s' "$b"
    [ "${CI:-}" = true ] || size strip "target/release/$b" "x86-$b"
    size aarch64-linux-gnu-strip "target/$target/release/$b" "arm-$b"
    printf '\n'
done
step "done"
