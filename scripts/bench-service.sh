#!/usr/bin/env bash
# Service benchmarks (docs/benchmarks.md#service-benchmarks): starts `air2 serve` with
# the built-in models in each configuration, drives it with `air2 loadtest`
# at concurrency 1, 4 and 16, and prints one JSON line per run, plus the
# server's own per-stage means from /metrics. Run on an otherwise idle
# machine:
#   scripts/bench-service.sh [SCENARIOS.tfrecord] [SECONDS]
# then `cargo bench --bench inference` for the bare ONNX Runtime times.
set -euo pipefail
cd "$(dirname "$0")/.."
SCEN=${1:-tests/fixtures/intersections.tfrecord}
SECS=${2:-15}
cargo build --release --locked -q
BIN=target/release/air2
PORT=${PORT:-50071}
MPORT=${MPORT:-9171}
run_server() { # name, env...
    local name=$1; shift
    env "$@" $BIN serve --addr 127.0.0.1:$PORT --metrics-addr 127.0.0.1:$MPORT 2>/tmp/air2-bench-$name.log &
    SERVER=$!
    for _ in $(seq 1 300); do $BIN health --addr 127.0.0.1:$PORT >/dev/null 2>&1 && return; sleep 0.1; done
    echo "server $name did not start" >&2; exit 1
}
stage_means() { # mean seconds per stage from the Prometheus histograms
    curl -s 127.0.0.1:$MPORT/metrics 2>/dev/null | awk '
      /^air2_stage_duration_seconds_sum/ { match($0, /stage="[a-z_]+"/); s=substr($0, RSTART+7, RLENGTH-8); sum[s]=$2 }
      /^air2_stage_duration_seconds_count/ { match($0, /stage="[a-z_]+"/); s=substr($0, RSTART+7, RLENGTH-8); cnt[s]=$2 }
      END { printf "{"; sep=""; for (s in sum) { printf "%s\"%s_ms\": %.3f", sep, s, 1000*sum[s]/cnt[s]; sep=", " } print "}" }'
}
VARIANTS=${VARIANTS:-"default womd batching_on delay_500us spinning_on sessions_2"}
for variant in $VARIANTS; do
    case $variant in
        default|womd) envs=() ;;
        batching_on) envs=(AIR2__BATCHING__ENABLED=true) ;;
        batching_off) envs=(AIR2__BATCHING__ENABLED=false) ;;
        delay_500us) envs=(AIR2__BATCHING__ENABLED=true AIR2__BATCHING__MAX_BATCH_DELAY_US=500) ;;
        spinning_on) envs=(AIR2__MODELS__SPINNING=true) ;;
        sessions_2) envs=(AIR2__MODELS__SESSIONS=2) ;;
        *) echo "unknown variant $variant" >&2; exit 2 ;;
    esac
    for c in 1 4 16; do
        form=()
        [ "$variant" = womd ] && form=(--womd)
        run_server "$variant" "${envs[@]}"
        $BIN loadtest --addr 127.0.0.1:$PORT --scenarios "$SCEN" "${form[@]}" --concurrency "$c" --duration 2 --json >/dev/null  # warm
        r=$($BIN loadtest --addr 127.0.0.1:$PORT --scenarios "$SCEN" "${form[@]}" --concurrency "$c" --duration "$SECS" --json)
        echo "{\"variant\": \"$variant\", \"c\": $c, \"stages\": $(stage_means), \"loadtest\": $r}"
        kill -TERM $SERVER; wait $SERVER || true
    done
done
