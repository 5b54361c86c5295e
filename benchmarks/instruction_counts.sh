#!/usr/bin/env bash
# Instructions per iteration of the tracker's kernels (rust/core/examples/stage_instructions.rs),
# counted by callgrind: exactly repeatable on a shared machine where wall time is not. Each stage
# runs with ITERS=0 and ITERS=N; the difference over N is the kernel's own count (scene setup
# cancels). Needs valgrind. Usage: benchmarks/instruction_counts.sh [N] [stage ...]
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:-3}"
shift || true
stages=("$@")
[ ${#stages[@]} -gt 0 ] || stages=(linearize reduce energies track trace)
command -v valgrind > /dev/null || { echo "valgrind is needed (apt install valgrind)" >&2; exit 1; }
cargo build --release -q -p ddso-core --features testing --example stage_instructions
bin=target/release/examples/stage_instructions
count() { ITERS="$1" valgrind --tool=callgrind --callgrind-out-file=/dev/null "$bin" "$2" 2>&1 | awk '/Collected/ {print $4}'; }
echo "| stage | instructions per iteration |"
echo "|---|---|"
for s in "${stages[@]}"; do
    a=$(count 0 "$s")
    b=$(count "$n" "$s")
    echo "| $s | $(( (b - a) / n )) |"
done
