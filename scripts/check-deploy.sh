#!/usr/bin/env bash
# Offline checks of the deployment files: Dockerfile (hadolint, COPY sources),
# deploy/air2.toml, the Kubernetes manifests and the Kustomize builds of the
# base and overlays (against pinned Kubernetes schemas), the compose stack and
# the Grafana dashboard. What each check is: scripts/check_deploy.py.
#
# Needs python3 (3.11+), PyPI and kubectl 1.27 or newer (for the Kustomize v5
# built into it), nothing else: no Docker and no cluster. The Python tools are
# pinned (scripts/check-deploy-requirements.txt) and installed once into
# out/check-deploy/ (git-ignored); later runs reuse them. The base and the
# overlays are rendered by `kubectl kustomize DIR` with kubectl's defaults,
# i.e. exactly what `kubectl apply -k DIR` would send; it reads only the local
# files and talks to no cluster. KUBECTL=/path/to/kubectl picks another
# kubectl; without one the script stops at once and says how to install it.
#
# Exit status: 0 if every check passed.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
KUBECTL=${KUBECTL:-kubectl}
DIR=out/check-deploy
VENV=$DIR/venv
mkdir -p "$DIR"

# --- kubectl, first: without it the Kustomize checks cannot run at all.
no_kubectl() {
    cat >&2 <<EOF
check-deploy: $1
The Kustomize base and overlays are rendered with \`kubectl kustomize\` (no
cluster needed), which takes kubectl 1.27 or newer (Kustomize v5). Install it
with one of:
  - Debian/Ubuntu: apt-get install kubectl, from the Kubernetes apt repository
    (pkgs.k8s.io, see https://kubernetes.io/docs/tasks/tools/install-kubectl-linux/)
    or Google Cloud's (its kubectl package). Not Debian's own kubernetes-client:
    bookworm's is kubectl 1.20, whose Kustomize is too old.
  - the kubectl binary: https://dl.k8s.io/release/v1.32.4/bin/linux/amd64/kubectl
    (arm64: .../linux/arm64/kubectl), then install -m 0755 kubectl /usr/local/bin/
or point KUBECTL at one: KUBECTL=/path/to/kubectl bash scripts/check-deploy.sh
EOF
    exit 1
}
KUBECTL_PATH=$(command -v "$KUBECTL") || no_kubectl "FAIL: kubectl not found (KUBECTL=$KUBECTL)"
KVERSION=$("$KUBECTL_PATH" version --client -o yaml 2>/dev/null || true)
KUSTOMIZE_VERSION=$(sed -n 's/^kustomizeVersion: *//p' <<<"$KVERSION")
KUBECTL_VERSION=$(sed -n 's/^ *gitVersion: *//p' <<<"$KVERSION" | head -n1)
case $KUSTOMIZE_VERSION in
    v[5-9].* | v[1-9][0-9].*) ;;
    *) no_kubectl "FAIL: $KUBECTL_PATH (${KUBECTL_VERSION:-version unknown}) has Kustomize ${KUSTOMIZE_VERSION:-unknown}; v5 or newer is needed" ;;
esac
echo "kubectl $KUBECTL_VERSION ($KUBECTL_PATH), Kustomize $KUSTOMIZE_VERSION"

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

AIR2_HADOLINT=$HADOLINT AIR2_KUBECTL=$KUBECTL_PATH exec "$RUNPY" scripts/check_deploy.py
