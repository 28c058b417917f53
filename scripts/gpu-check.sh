#!/usr/bin/env bash
# The GPU check of deploy/TRAINING.md, for a machine with a GPU and its
# Vulkan driver: builds the trainer with --features vulkan, runs the parity
# tests on DEVICE (default vulkan:0) instead of lavapipe, then times STEPS
# AIR steps (batch 16) of the small and efficient backbones on DEVICE and on
# flex, printing seconds per step and images per second as JSON lines.
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=${DEVICE:-vulkan:0}
STEPS=${STEPS:-12}
WORK=${WORK:-$(mktemp -d)}
mkdir -p "$WORK"
cargo build --release -q -p air2-train --features vulkan
AIR2_TEST_VULKAN_DEVICE=$DEVICE cargo test --release -q -p air2-train --features vulkan --bin air2-train vulkan_tests -- --nocapture
T=target/release/air2-train
$T simulate --scenarios 200 --seed 3 --out "$WORK/s.tfrecord" >/dev/null
$T examples --scenarios "$WORK/s.tfrecord" --out "$WORK/shard" >/dev/null 2>&1
$T anchors --shards "$WORK/shard" --out "$WORK/anchors.json" >/dev/null
for backbone in small efficient; do
    for device in "$DEVICE" flex; do
        steps=$STEPS
        [ "$device" = flex ] && [ "$backbone" = efficient ] && steps=4
        run="$WORK/run-$backbone-${device//[:,]/_}"
        printf 'shards = ["%s"]\nanchors = "%s"\nout = "%s"\nbackbone = "%s"\nsteps = %d\nbatch_size = 16\ndevice = "%s"\n' \
            "$WORK/shard" "$WORK/anchors.json" "$run" "$backbone" "$steps" "$device" > "$run.toml"
        $T train-air --config "$run.toml" >/dev/null 2>&1
        python3 - "$run/log.jsonl" "$backbone" "$device" <<'PY'
import json, statistics, sys
log = [json.loads(l) for l in open(sys.argv[1])]
s = statistics.median(l["seconds"] for l in log[2:])
print(json.dumps({"backbone": sys.argv[2], "device": sys.argv[3], "median_step_s": round(s, 4),
                  "images_per_s": round(16 / s, 1), "median_data_wait_s": statistics.median(l["data_wait_seconds"] for l in log[2:])}))
PY
    done
done
