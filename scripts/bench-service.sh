#!/usr/bin/env bash
# Service benchmarks (docs/benchmarks.md#service-benchmarks). Measures, in
# one run on an otherwise idle machine:
#   1. the bare ONNX Runtime floor of one request: the AIR call and the AIR²
#      call on two images each, in-process, with the server's default
#      session options (`cargo bench --bench inference`, criterion medians);
#   2. for each server configuration (VARIANTS) and concurrency (CONCURRENCY),
#      `air2 serve` with the built-in models driven by `air2 loadtest` on
#      SCENARIOS, and the server's own per-stage means from /metrics.
# It prints one JSON line per run, then a table: p50 and throughput against
# the floor (p50 / floor; throughput / (1 / floor)), and ms per request in
# each stage.
#
#   scripts/bench-service.sh [SCENARIOS.tfrecord] [SECONDS]
#   FORM=womd|snapshot  VARIANTS="default sessions_2"  CONCURRENCY="1 2 4"
#
# SCENARIOS may be a real WOMD file (../shared/womd/real-1.tfrecord): the
# load tester falls back to tracks_to_predict where a scene names no
# objects_of_interest, and AGENTS=A,B names the pair instead.
set -euo pipefail
cd "$(dirname "$0")/.."
SCEN=${1:-tests/fixtures/intersections.tfrecord}
SECS=${2:-10}
FORM=${FORM:-womd}
VARIANTS=${VARIANTS:-"default"}
CONCURRENCY=${CONCURRENCY:-"1 2 4"}
cargo build --release --locked -q
BIN=target/release/air2
PORT=${PORT:-50071}
MPORT=${MPORT:-9171}

# --- 1. the floor ---
# criterion prints "time:   [low unit median unit high unit]" per benchmark.
floor=$(cargo bench --locked -q --bench inference -- '^ort/air_2_images$|^ort/air2_2_images$' 2>/dev/null |
    python3 -c '
import re, sys
scale = {"ns": 1e-6, "µs": 1e-3, "us": 1e-3, "ms": 1.0, "s": 1e3}
medians = [float(m[0]) * scale[m[1]] for m in re.findall(r"time:\s+\[\S+ \S+ (\S+) (\S+) ", sys.stdin.read())]
sys.exit("expected 2 medians, got %d" % len(medians)) if len(medians) != 2 else print("%.3f" % sum(medians))
') || { echo "the inference benchmark did not run" >&2; exit 1; }
echo "{\"floor_ms\": $floor, \"note\": \"AIR + AIR² on two images each, bare ONNX Runtime, criterion medians\"}"

run_server() { # name, env...
    local name=$1; shift
    env "$@" $BIN serve --addr 127.0.0.1:$PORT --metrics-addr 127.0.0.1:$MPORT 2>/tmp/air2-bench-$name.log &
    SERVER=$!
    for _ in $(seq 1 300); do $BIN health --addr 127.0.0.1:$PORT >/dev/null 2>&1 && return; sleep 0.1; done
    echo "server $name did not start" >&2; exit 1
}
stage_ms() { # ms per request in each stage, from the Prometheus histograms
    curl -s 127.0.0.1:$MPORT/metrics 2>/dev/null | awk -v reqs="$1" '
      /^air2_stage_duration_seconds_sum/ { match($0, /stage="[a-z_]+"/); s=substr($0, RSTART+7, RLENGTH-8); sum[s]=$2 }
      END { printf "{"; sep=""; for (s in sum) { printf "%s\"%s\": %.3f", sep, s, 1000*sum[s]/reqs; sep=", " } print "}" }'
}
form=(); [ "$FORM" = womd ] && form=(--womd)
agents=(); [ -n "${AGENTS:-}" ] && agents=(--agents "$AGENTS")
rows=()
for variant in $VARIANTS; do
    case $variant in
        default) envs=() ;;
        batching_on) envs=(AIR2__BATCHING__ENABLED=true) ;;
        sessions_2) envs=(AIR2__MODELS__SESSIONS=2) ;;
        wide_only) envs=(AIR2__MODELS__ADAPTIVE_WIDTH=false) ;;
        concurrent_2) envs=(AIR2__SERVER__MAX_CONCURRENT_REQUESTS=2) ;;
        concurrent_4) envs=(AIR2__SERVER__MAX_CONCURRENT_REQUESTS=4) ;;
        wide_only_concurrent_4) envs=(AIR2__MODELS__ADAPTIVE_WIDTH=false AIR2__SERVER__MAX_CONCURRENT_REQUESTS=4) ;;
        spinning_on) envs=(AIR2__MODELS__SPINNING=true) ;;
        *) echo "unknown variant $variant" >&2; exit 2 ;;
    esac
    for c in $CONCURRENCY; do
        run_server "$variant" "${envs[@]}"
        load=($BIN loadtest --addr 127.0.0.1:$PORT --scenarios "$SCEN" "${form[@]}" "${agents[@]}" --concurrency "$c" --json)
        "${load[@]}" --duration 2 >/dev/null  # warm-up, not counted below
        before=$(stage_ms 1)
        r=$("${load[@]}" --duration "$SECS")
        reqs=$(echo "$r" | python3 -c 'import json,sys; d=json.load(sys.stdin); print(d["ok"] + d["errors"])')
        # Stage sums since start, minus the warm-up's, per measured request.
        after=$(stage_ms 1)
        stages=$(python3 -c 'import json,sys; b,a,n=json.loads(sys.argv[1]),json.loads(sys.argv[2]),int(sys.argv[3]); print(json.dumps({k: round((a[k]-b.get(k,0))/n, 3) for k in sorted(a)}))' "$before" "$after" "$reqs")
        echo "{\"variant\": \"$variant\", \"c\": $c, \"form\": \"$FORM\", \"stage_ms_per_request\": $stages, \"loadtest\": $r}"
        rows+=("$(python3 -c 'import json,sys; d=json.loads(sys.argv[1]); s=json.loads(sys.argv[2]); f=float(sys.argv[3])
print("| %s | %s | %.2f | %.2fx | %.1f | %.0f%% | %.2f | %.2f | %.2f | %d |" % (sys.argv[4], sys.argv[5], d["latency_ms"]["p50"], d["latency_ms"]["p50"]/f, d["throughput_rps"], 100*d["throughput_rps"]*f/1000, s.get("prepare",0), s.get("rerasterize",0), s.get("inference",0), d["errors"]))' "$r" "$stages" "$floor" "$variant" "$c")")
        kill -TERM $SERVER; wait $SERVER || true
    done
done
echo
echo "floor (bare ONNX Runtime, AIR + AIR² on 2 images each): $floor ms; scenes: $SCEN ($FORM)"
echo
echo "| variant | c | p50 ms | p50 / floor | req/s | of 1/floor | prepare ms | rerasterize ms | inference ms | errors |"
echo "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
printf '%s\n' "${rows[@]}"
