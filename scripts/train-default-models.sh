#!/usr/bin/env bash
# Trains the default AIR and AIR² (re-rasterized) models from simulated
# scenes and copies them to models/. Every size is a variable so the same
# script makes the shipped models and quick interim ones:
#   SCENARIOS=1000 AIR_STEPS=300 AIR2_STEPS=150 scripts/train-default-models.sh
# Output: $WORK/{data,runs}, models/air.onnx, models/air2.onnx, and
# $WORK/train.log with each command's wall time.
set -euo pipefail
cd "$(dirname "$0")/.."
SCENARIOS=${SCENARIOS:-1000}
SEED=${SEED:-100}
AIR_STEPS=${AIR_STEPS:-300}
AIR2_STEPS=${AIR2_STEPS:-150}
VERSION=${VERSION:-interim}
WORK=${WORK:-target/default-models}
mkdir -p "$WORK/data" "$WORK/runs"
cargo build --release -p air2-train --locked
T=target/release/air2-train
log() { echo "$(date -u +%FT%TZ) $*" | tee -a "$WORK/train.log"; }
step() { local s=$SECONDS; log "+ $*"; "$@"; log "  took $((SECONDS - s)) s"; }
step $T simulate --scenarios "$SCENARIOS" --seed "$SEED" --out "$WORK/data/train.tfrecord"
step $T examples --scenarios "$WORK/data/train.tfrecord" --out "$WORK/data/shard"
step $T anchors --shards "$WORK/data/shard" --out "$WORK/data/anchors.json"
cat > "$WORK/air.toml" <<TOML
shards = ["$WORK/data/shard"]
anchors = "$WORK/data/anchors.json"
out = "$WORK/runs/air"
name = "air2-air"
version = "$VERSION"
steps = $AIR_STEPS
seed = $SEED
TOML
step $T train-air --config "$WORK/air.toml"
step $T examples --scenarios "$WORK/data/train.tfrecord" --out "$WORK/data/pairs-rr" \
    --kind interaction-rerasterized --air "$WORK/runs/air/air.onnx"
cat > "$WORK/joint.toml" <<TOML
shards = ["$WORK/data/pairs-rr"]
anchors = "$WORK/data/anchors.json"
air_run = "$WORK/runs/air"
out = "$WORK/runs/joint"
name = "air2-joint"
version = "$VERSION"
steps = $AIR2_STEPS
seed = $SEED
TOML
step $T train-air2 --config "$WORK/joint.toml"
cp "$WORK/runs/air/air.onnx" models/air.onnx
cp "$WORK/runs/joint/air2.onnx" models/air2.onnx
log "models/air.onnx $(stat -c %s models/air.onnx) bytes, models/air2.onnx $(stat -c %s models/air2.onnx) bytes"
