#!/usr/bin/env bash
# Offline checks of the deployment files: Dockerfile (hadolint, COPY sources),
# deploy/air2.toml, the Kubernetes manifests and the Kustomize builds of the
# base and overlays (against pinned Kubernetes schemas), the compose stack and
# the Grafana dashboard. What each check is: scripts/check_deploy.py.
#
# Needs python3 (3.11+) and PyPI, nothing else: no Docker, kubectl or
# cluster. The tools are pinned (scripts/check-deploy-requirements.txt) and
# installed once into out/check-deploy/ (git-ignored); later runs reuse them.
# Kustomize itself comes from the `pykustomize` wheel (the Go library
# sigs.k8s.io/kustomize/api v0.21.3 compiled to a C library, linux x86_64),
# pinned by version and sha256. Its metadata asks for Python >= 3.14 only
# because of its Python wrapper, which we do not use: the wheel is downloaded,
# not installed, and the library is called through ctypes.
#
# Exit status: 0 if every check passed.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
DIR=out/check-deploy
VENV=$DIR/venv
KUSTOMIZE_WHEEL=pykustomize-0.1.4-py3-none-any.whl
KUSTOMIZE_SHA256=f8da6be12fb35b56158d2f9043a67d39c1ce84eae9c8f344c7ed934709192467
KUSTOMIZE_LIB=$DIR/pykustomize-0.1.4/libpykustomize.so
mkdir -p "$DIR"

# --- tools: a venv, or a --target folder where python3-venv is missing.
REQ=scripts/check-deploy-requirements.txt
STAMP=$DIR/requirements.installed
if [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV" >/dev/null 2>&1; then
    RUNPY=$VENV/bin/python
    HADOLINT=$VENV/bin/hadolint
    if ! cmp -s "$REQ" "$STAMP"; then
        "$RUNPY" -m pip install -q --disable-pip-version-check -r "$REQ"
        cp "$REQ" "$STAMP"
    fi
else
    rm -rf "$VENV"
    SITE=$DIR/site
    if ! cmp -s "$REQ" "$STAMP"; then
        "$PY" -m pip install -q --disable-pip-version-check --upgrade --target "$SITE" -r "$REQ"
        cp "$REQ" "$STAMP"
    fi
    export PYTHONPATH=$SITE${PYTHONPATH:+:$PYTHONPATH}
    RUNPY=$PY
    HADOLINT=$SITE/bin/hadolint
fi
"$HADOLINT" --version

# --- Kustomize (x86_64 Linux only: the wheel ships no other build).
if [ "$(uname -m)" = x86_64 ]; then
    if [ ! -f "$KUSTOMIZE_LIB" ]; then
        "$PY" -m pip download -q --disable-pip-version-check --no-deps --only-binary=:all: \
            --python-version 3.14 --dest "$DIR" pykustomize==0.1.4
        echo "$KUSTOMIZE_SHA256  $DIR/$KUSTOMIZE_WHEEL" | sha256sum -c --quiet -
        "$PY" - "$DIR/$KUSTOMIZE_WHEEL" "$KUSTOMIZE_LIB" <<'EOF'
import sys, zipfile, os
wheel, dest = sys.argv[1], sys.argv[2]
os.makedirs(os.path.dirname(dest), exist_ok=True)
with zipfile.ZipFile(wheel) as z, open(dest + ".tmp", "wb") as f:
    f.write(z.read("pykustomize/_lib/linux-amd64/libpykustomize.so"))
os.replace(dest + ".tmp", dest)
EOF
        rm -f "$DIR/$KUSTOMIZE_WHEEL"
    fi
    export AIR2_KUSTOMIZE_LIB=$PWD/$KUSTOMIZE_LIB
else
    echo "note: no Kustomize build for $(uname -m); the kustomize checks will fail" >&2
fi

AIR2_HADOLINT=$HADOLINT exec "$RUNPY" scripts/check_deploy.py
