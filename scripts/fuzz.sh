#!/usr/bin/env bash
# Runs the cargo-fuzz targets (fuzz/) for SECONDS each, one after the other:
#   bash scripts/fuzz.sh [SECONDS] [TARGET...]     (default: 60, all targets)
# CI runs the 60 s smoke; docs/reliability.md#fuzzing records the long
# runs (1800 s per target). Installs cargo-fuzz from crates.io if missing;
# libFuzzer needs nightly flags, which RUSTC_BOOTSTRAP=1 allows on stable.
#
# New corpus entries go to fuzz/corpus/<target>/ (git-ignored), read on top
# of the committed seeds fuzz/seeds/<target>/. A failing input is written to
# fuzz/artifacts/<target>/ and the script exits non-zero; after fixing it,
# copy the input to fuzz/regressions/<target>/ so that
# crates/air2-core/tests/fuzz_regressions.rs replays it on every `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."

seconds=${1:-60}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(request tfrecord)

if ! command -v cargo-fuzz >/dev/null 2>&1; then
    cargo install cargo-fuzz --locked --version 0.13.2
fi

export RUSTC_BOOTSTRAP=1
# The targets depend on air2-core only (no server, no ONNX Runtime).
mkdir -p out/fuzz
cd fuzz
cargo fuzz build
status=0
for t in "${targets[@]}"; do
    mkdir -p "corpus/$t"
    log="../out/fuzz/$t.log"
    echo "== fuzz $t for ${seconds}s (log: out/fuzz/$t.log)"
    if cargo fuzz run "$t" "corpus/$t" "seeds/$t" -- \
        -max_total_time="$seconds" -rss_limit_mb=4096 -timeout=10 -print_final_stats=1 >"$log" 2>&1; then
        echo "$t: $(grep -E '^stat::number_of_executed_units' "$log" | awk '{print $2}') executions, no failure"
    else
        status=1
        echo "$t: FAILED; the input is under fuzz/artifacts/$t/; the log's end:"
        tail -40 "$log"
    fi
done
exit $status
