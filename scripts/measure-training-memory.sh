#!/usr/bin/env bash
# Peak memory of a training run against the number of shards it reads
# (deploy/TRAINING.md#memory). Simulates SCENES scenes as PARTS files of
# equal size, makes one marginal shard per file, and trains AIR for STEPS
# steps on the first 1, PARTS/10 and PARTS shards. Prints, per run, the
# shards, their rows and bytes, the peak RSS the trainer logged, and the
# median time a step waited for its batch.
#
#   scripts/measure-training-memory.sh              # 2000 scenes, 100 shards
#   SCENES=400 PARTS=20 scripts/measure-training-memory.sh
set -euo pipefail
cd "$(dirname "$0")/.."
SCENES=${SCENES:-2000}
PARTS=${PARTS:-100}
STEPS=${STEPS:-20}
WORK=${WORK:-$(mktemp -d)}
mkdir -p "$WORK"
cargo build --release -q -p air2-train
T=target/release/air2-train
per=$((SCENES / PARTS))
for i in $(seq 0 $((PARTS - 1))); do
    [ -d "$WORK/part-$i" ] && continue
    $T simulate --scenarios "$per" --seed $((1000 + i)) --out "$WORK/s-$i.tfrecord" >/dev/null
    $T examples --scenarios "$WORK/s-$i.tfrecord" --out "$WORK/part-$i" >/dev/null 2>&1
    rm "$WORK/s-$i.tfrecord"
done
$T anchors --shards "$WORK/part-0" --out "$WORK/anchors.json" >/dev/null
for n in 1 $((PARTS / 10)) "$PARTS"; do
    list=$(for i in $(seq 0 $((n - 1))); do printf '"%s/part-%d", ' "$WORK" "$i"; done)
    cat > "$WORK/air-$n.toml" <<TOML
shards = [${list%, }]
anchors = "$WORK/anchors.json"
out = "$WORK/run-$n"
steps = $STEPS
batch_size = 16
TOML
    rm -rf "$WORK/run-$n"
    $T train-air --config "$WORK/air-$n.toml" >/dev/null 2>&1
    python3 - "$WORK" "$n" <<'PY'
import json, statistics, sys, pathlib
work, n = pathlib.Path(sys.argv[1]), int(sys.argv[2])
rows = sum(json.loads((work / f"part-{i}" / "meta.json").read_text())["rows"] for i in range(n))
size = sum(f.stat().st_size for i in range(n) for f in (work / f"part-{i}").iterdir())
log = [json.loads(l) for l in (work / f"run-{n}" / "log.jsonl").read_text().splitlines()]
peak = max(l["peak_rss_bytes"] for l in log)
wait = statistics.median(l["data_wait_seconds"] for l in log[2:])
step = statistics.median(l["seconds"] for l in log[2:])
print(json.dumps({"shards": n, "rows": rows, "shard_mb": round(size / 2**20), "peak_rss_mb": round(peak / 2**20),
                  "median_step_s": round(step, 3), "median_data_wait_s": round(wait, 4)}))
PY
done
