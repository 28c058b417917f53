#!/usr/bin/env bash
# Interleaved A/B of two or more `air2` release binaries on one scene file
# (docs/benchmarks.md, "The same on a 2-core AMD EPYC"): on a VM whose speed
# drifts over minutes, only runs alternated in one session compare. For
# each repetition, binary and concurrency: start `BIN serve` with the
# built-in models, a 2 s warm-up of `air2 loadtest`, then SECONDS of it
# (WOMD bytes), and the server's own stage means from /metrics. One line
# per run: p50, throughput and ms per request in prepare, rerasterize and
# inference.
#
#   scripts/ab-service.sh SCENARIOS SECONDS "1 4" BIN_A BIN_B [BIN...]
#   REPS=3 (default)  ENVS="AIR2__SERVER__MAX_CONCURRENT_REQUESTS=4"
#
# To build the "before" binary: git worktree add /tmp/before REV &&
# (cd /tmp/before && cargo build --release) && cp /tmp/before/target/release/air2 /tmp/air2-before
# A copied binary finds ONNX Runtime in the build folder it was built in, or
# next to itself: keep that folder, or copy target/release/build/air2-*/out/
# onnxruntime/libonnxruntime.so.* beside it (or set ORT_DYLIB_PATH).
set -euo pipefail
[ $# -ge 5 ] || { sed -n 2,18p "$0"; exit 2; }
# A server left behind would hold the port for the next run.
server=
trap '[ -n "$server" ] && kill "$server" 2>/dev/null; true' EXIT
SCEN=$1; SECS=$2; CONC=$3; shift 3
PORT=${PORT:-50077}; MPORT=${MPORT:-9177}
stage_sums() { curl -s 127.0.0.1:$MPORT/metrics | grep '^air2_stage_duration_seconds_sum' | tr '\n' ' '; }
for rep in $(seq 1 "${REPS:-3}"); do
  for bin in "$@"; do
    for c in $CONC; do
      # shellcheck disable=SC2086
      env ${ENVS:-} "$bin" serve --addr 127.0.0.1:$PORT --metrics-addr 127.0.0.1:$MPORT 2>/dev/null &
      server=$!
      for _ in $(seq 1 300); do "$bin" health --addr 127.0.0.1:$PORT >/dev/null 2>&1 && break; sleep 0.1; done
      load=("$bin" loadtest --addr 127.0.0.1:$PORT --scenarios "$SCEN" --womd --concurrency "$c")
      "${load[@]}" --duration 2 >/dev/null
      before=$(stage_sums)
      report=$("${load[@]}" --duration "$SECS" --json)
      after=$(stage_sums)
      python3 - "$rep" "$bin" "$c" "$report" "$before" "$after" <<'PY'
import json, re, sys
rep, binary, c, report, before, after = sys.argv[1:]
d = json.loads(report)
n = d["ok"] + d["errors"]
sums = lambda s: {k: float(v) for k, v in re.findall(r'stage="(\w+)"\} (\S+)', s)}
b, a = sums(before), sums(after)
ms = {k: round(1000 * (a[k] - b.get(k, 0)) / n, 2) for k in ("prepare", "rerasterize", "inference") if k in a}
print(json.dumps({"rep": int(rep), "bin": binary, "c": int(c), "p50_ms": d["latency_ms"]["p50"],
                  "rps": round(d["throughput_rps"], 1), "errors": d["errors"], "stage_ms": ms}))
PY
      kill "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true; server=
    done
  done
done
