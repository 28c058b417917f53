#!/usr/bin/env python3
"""Offline checks of the deployment files (run by scripts/check-deploy.sh).

Every check prints one line, PASS or FAIL with the reason; the exit status is
1 if any failed. Needs the packages of scripts/check-deploy-requirements.txt
and, for the Kustomize builds, kubectl (AIR2_KUBECTL, else `kubectl` on the
PATH): `kubectl kustomize DIR` renders each build with kubectl's defaults, as
`kubectl apply -k DIR` would, from the local files and without a cluster.

Checks:
- Dockerfile(s): hadolint clean; every `# hadolint ignore=` has a reason
  comment above it; base images pinned by tag; every COPY source exists in
  the build context (and is not excluded by .dockerignore) or is an output of
  a `cargo build` in the stage it is copied from; the ONNX Runtime path
  matches build.rs; the build commands are CI's; EXPOSE, HEALTHCHECK, USER.
- deploy/air2.toml: parses, has every key of the service doc's Configuration
  table (docs/service.md, or README.md where that has the table) at its
  default (except the container's deliberate overrides), and the Kubernetes
  base's copy is identical.
- Kubernetes: every manifest file, and `kustomize build` of the base and of
  each overlay, validates against the pinned Kubernetes schemas (strict:
  unknown fields are errors; a kind without a schema is an error), plus the
  properties the deployment relies on (probes, drain vs grace period,
  security context, thread count, headless Service, HPA/PDB selectors,
  ConfigMap reference, the overlays' models and replicas, the Indexed Job).
- Training on a GPU (training/train-air-job.yaml and the Dockerfile's
  trainer-gpu target): one pod with `nvidia.com/gpu: 1` and the GPU
  toleration, `train-air --resume`, the ConfigMap's air.toml (TOML, only
  TrainConfig's keys, a Vulkan device, `out` on the run PVC, the examples
  Job's shards on their read-only mount, 0 < checkpoint_every <= steps), the
  image (workspace version, the trainer-gpu target: `--features vulkan`,
  libvulkan1, NVIDIA_DRIVER_CAPABILITIES with graphics), and kubectl's
  reading of the file (`kubectl kustomize` of a folder listing it).
- Compose: parses; services, ports, pinned images, mounted files exist; the
  Prometheus target is air2's metrics port; Grafana provisioning parses.
- Grafana dashboard: valid JSON, unique panel ids, every query uses only
  metrics the service exports (src/service/telemetry.rs) with the right
  histogram suffixes; the service doc lists every metric.
"""

from __future__ import annotations

import fnmatch
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import yaml
import kubernetes_validate.utils as kv

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "out" / "check-deploy"
K8S = ROOT / "deploy" / "kubernetes"
# The Kubernetes versions the manifests are validated against: the oldest
# supported (1.31: native gRPC probes, autoscaling/v2, policy/v1 PDBs and
# Indexed Jobs with backoffLimitPerIndex all exist there) and the newest
# schema kubernetes-validate ships.
KUBE_VERSIONS = ["1.31.0", "1.37.0"]
OVERLAYS = ["base", "overlays/dev", "overlays/prod"]
# Where the service's Configuration table and metrics list live: the first of
# these with a `### Configuration` heading.
SERVICE_DOCS = [ROOT / "docs" / "service.md", ROOT / "README.md"]
# Values deploy/air2.toml sets differently from the built-in defaults, on purpose.
CONTAINER_OVERRIDES = {"logging.format": "json"}

results: list[tuple[bool, str]] = []


def check(ok: bool, what: str, why: str = "") -> bool:
    results.append((ok, what))
    print(("PASS " if ok else "FAIL ") + what + ("" if ok or not why else f": {why}"), flush=True)
    return ok


def rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


# ----------------------------------------------------------------- sources --

def ort_version() -> str:
    m = re.search(r'const ORT_VERSION: &str = "([^"]+)"', (ROOT / "build.rs").read_text())
    assert m, "build.rs: ORT_VERSION not found"
    return m.group(1)


def telemetry_metrics() -> dict[str, str]:
    """Metric name -> kind (counter, gauge, histogram) from the service's code."""
    src = (ROOT / "src" / "service" / "telemetry.rs").read_text()
    return {m.group(2): m.group(1) for m in re.finditer(r'describe_(counter|gauge|histogram)!\(\s*"([a-z0-9_]+)"', src)}


def service_doc() -> Path:
    for p in SERVICE_DOCS:
        if p.exists() and re.search(r"^### Configuration$", p.read_text(), re.M):
            return p
    return SERVICE_DOCS[-1]


def config_table(doc: Path) -> dict[str, str]:
    """key -> default text, from the doc's Configuration table."""
    parts = re.split(r"^### Configuration$", doc.read_text(), maxsplit=1, flags=re.M)
    if len(parts) < 2:
        return {}
    sec = parts[1]
    rows = {}
    for line in sec.splitlines():
        m = re.match(r"^\| `([a-z0-9_.*]+)`(?:, `([a-z0-9_.]+)`)? \| (.+?) \| (.*) \|$", line)
        if m:
            # limits.* lists its defaults in the meaning column.
            default = m.group(3) if m.group(1) != "limits.*" else m.group(4)
            rows[m.group(1)] = default
            if m.group(2):
                rows[m.group(2)] = default
        elif rows and not line.startswith("|"):
            break
    return rows


# -------------------------------------------------------------- Dockerfile --

def dockerfile_instructions(path: Path) -> list[tuple[int, str, str, list[str]]]:
    """(line, INSTRUCTION, args text, comment lines just above) per instruction."""
    out, comments, buf, start = [], [], "", 0
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.rstrip()
        if not buf:
            if not line.strip():
                comments = []
                continue
            if line.lstrip().startswith("#"):
                comments.append(line.strip())
                continue
            start = n
        elif line.lstrip().startswith("#"):
            continue  # a comment inside a continued instruction
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.strip().partition(" ")
        out.append((start, word.upper(), rest.strip(), comments))
        buf, comments = "", []
    return out


def dockerignore_patterns() -> list[tuple[bool, str]]:
    f = ROOT / ".dockerignore"
    pats = []
    if f.exists():
        for line in f.read_text().splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            neg = line.startswith("!")
            pats.append((neg, os.path.normpath(line.lstrip("!").lstrip("/"))))
    return pats


def excluded_by_dockerignore(path: str, pats: list[tuple[bool, str]]) -> bool:
    """Docker's rule: the last pattern that matches the path or a parent decides."""
    parts = Path(path).parts
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    state = False
    for neg, pat in pats:
        if any(fnmatch.fnmatchcase(p, pat) or fnmatch.fnmatchcase(p, pat.replace("**/", "")) for p in prefixes):
            state = not neg
    return state


def copy_args(args: str) -> tuple[dict[str, str], list[str]]:
    flags = {}
    words = json.loads(args) if args.startswith("[") else shlex.split(args)
    while words and words[0].startswith("--"):
        k, _, v = words.pop(0)[2:].partition("=")
        flags[k] = v
    return flags, words


def check_dockerfile(path: Path, hadolint: str) -> None:
    name = rel(path)
    r = subprocess.run([hadolint, "--no-color", "--failure-threshold", "style", str(path)], capture_output=True, text=True)
    check(r.returncode == 0, f"{name}: hadolint clean (every rule, style and up)", (r.stdout + r.stderr).strip())

    instrs = dockerfile_instructions(path)
    text_lines = path.read_text().splitlines()
    for i, line in enumerate(text_lines):
        if re.match(r"^\s*#\s*hadolint\s+ignore=", line):
            above = text_lines[i - 1].strip() if i else ""
            check(above.startswith("#") and "hadolint" not in above, f"{name}:{i + 1}: `{line.strip()}` has a reason comment above it")

    ver = ort_version()
    pats = dockerignore_patterns()
    stages: dict[str, dict] = {}
    current: dict | None = None
    builds = {"-p air2": "target/release/air2", "-p air2-train": "target/release/air2-train"}
    for line, word, args, _ in instrs:
        if word == "FROM":
            m = re.match(r"^(?:--platform=\S+\s+)?(\S+)(?:\s+AS\s+(\S+))?$", args, re.I)
            image, alias = m.group(1), (m.group(2) or "").lower()
            parent = stages.get(image.lower())
            if parent is None:
                tag = image.split("@")[0].rsplit("/", 1)[-1]
                check(":" in tag and not tag.endswith(":latest"), f"{name}:{line}: base image {image} is pinned by tag")
            current = {"alias": alias, "workdir": parent["workdir"] if parent else "/",
                       "outputs": set(parent["outputs"]) if parent else set(), "user": None}
            stages[alias] = current
        elif word == "WORKDIR":
            current["workdir"] = os.path.join(current["workdir"], args)
        elif word == "USER":
            current["user"] = args
        elif word == "RUN" and "cargo build" in args:
            check("--release" in args and "--locked" in args, f"{name}:{line}: `{args}` is CI's build (--release --locked)")
            for flag, output in builds.items():
                if re.search(re.escape(flag) + r"(\s|$)", args):
                    current["outputs"].add(output)
            # build.rs writes the ONNX Runtime library into its OUT_DIR during
            # any cargo build; the stage collects it in /out/lib/.
            if "/out/lib" in args:
                ok = "target/release/build/air2-*/out/onnxruntime/libonnxruntime.so." in args
                check(ok, f"{name}:{line}: collects the ONNX Runtime library build.rs fetched into /out/lib/")
                current["outputs"].add("/out/lib/")
        elif word in ("COPY", "ADD"):
            flags, words = copy_args(args)
            srcs = words[:-1]
            if "from" in flags:
                src_stage = stages.get(flags["from"].lower())
                if not check(src_stage is not None, f"{name}:{line}: COPY --from={flags['from']} names an earlier stage"):
                    continue
                for s in srcs:
                    wd = src_stage["workdir"].rstrip("/") + "/"
                    r_ = s[len(wd):] if s.startswith(wd) else None
                    if s in src_stage["outputs"]:
                        check(True, f"{name}:{line}: {s} is built in stage {flags['from']}")
                    elif r_ is not None and r_ in src_stage["outputs"]:
                        check(True, f"{name}:{line}: {s} is built in stage {flags['from']}")
                    elif r_ is not None:
                        check((ROOT / r_).exists() and not excluded_by_dockerignore(r_, pats),
                              f"{name}:{line}: {s} exists in the build context (stage {flags['from']} copies it in)")
                    else:
                        check(False, f"{name}:{line}: {s}", f"outside {wd} of stage {flags['from']}: neither a build output nor a context file")
            else:
                for s in srcs:
                    p = os.path.normpath(s)
                    if p == ".":
                        check(True, f"{name}:{line}: COPY . (the context)")
                        continue
                    check((ROOT / p).exists(), f"{name}:{line}: {s} exists in the repository")
                    check(not excluded_by_dockerignore(p, pats), f"{name}:{line}: {s} is not excluded by .dockerignore")
    final = instrs and [i for i in instrs if i[1] == "FROM"][-1]
    last_stage = list(stages.values())[-1]
    check(last_stage["alias"] == "runtime", f"{name}: the default (last) stage is the service runtime")
    u = (last_stage["user"] or "0").split(":")[0]
    check(u.isdigit() and int(u) >= 10000, f"{name}: the runtime runs as a fixed non-root UID", f"USER {last_stage['user']}")
    tail = [i for i in instrs if i[0] >= final[0]]
    expose = " ".join(a for _, w, a, _ in tail if w == "EXPOSE").split()
    check({"50051", "9090"} <= set(expose), f"{name}: EXPOSE 50051 9090", " ".join(expose))
    hc = [a for _, w, a, _ in tail if w == "HEALTHCHECK"]
    check(bool(hc) and '"health"' in hc[0] and "127.0.0.1:50051" in hc[0], f"{name}: HEALTHCHECK runs `air2 health` on 50051")
    check(any(w == "STOPSIGNAL" and a == "SIGTERM" for _, w, a, _ in tail), f"{name}: STOPSIGNAL SIGTERM")
    ep = [a for _, w, a, _ in tail if w == "ENTRYPOINT"]
    cmd = [a for _, w, a, _ in tail if w == "CMD"]
    check(ep == ['["air2"]'] and cmd == ['["serve", "--config", "/etc/air2/air2.toml"]'],
          f"{name}: ENTRYPOINT air2, CMD serve --config /etc/air2/air2.toml", f"{ep} {cmd}")
    # runtime::locate looks in ../lib from the executable: /usr/local/lib.
    libs = [a for _, w, a, _ in tail if w == "COPY" and "/out/lib/" in a]
    check(bool(libs) and libs[0].split()[-1] == "/usr/local/lib/" and any(
        w == "COPY" and a.endswith("/usr/local/bin/air2") for _, w, a, _ in tail),
        f"{name}: ONNX Runtime {ver} in /usr/local/lib, beside ../lib of /usr/local/bin/air2")
    if any(st["alias"].startswith("trainer") for st in dockerfile_stages(instrs)):
        check_trainer_targets(path, instrs)


def workspace_version() -> str:
    return tomllib.loads((ROOT / "Cargo.toml").read_text())["workspace"]["package"]["version"]


def dockerfile_stages(instrs: list[tuple[int, str, str, list[str]]]) -> list[dict]:
    """One dict per FROM: alias, base image and the stage's instructions."""
    stages: list[dict] = []
    for ins in instrs:
        if ins[1] == "FROM":
            m = re.match(r"^(?:--platform=\S+\s+)?(\S+)(?:\s+AS\s+(\S+))?$", ins[2], re.I)
            stages.append({"alias": (m.group(2) or "").lower(), "image": m.group(1), "instrs": []})
        elif stages:
            stages[-1]["instrs"].append(ins)
    return stages


def build_commands(path: Path) -> dict[str, str]:
    """Target ("" for the default) -> image of the header's `docker build` lines."""
    out = {}
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        m = re.search(r"docker build (?:--target (\S+) )?-t (\S+) \.(\s|$)", line)
        if m:
            out[m.group(1) or ""] = m.group(2)
    return out


# The trainer images: target -> cargo features its build must have ("" none).
TRAINER_TARGETS = {"trainer": "", "trainer-gpu": "vulkan"}


def check_trainer_targets(path: Path, instrs: list[tuple[int, str, str, list[str]]]) -> None:
    """The trainer targets: CPU (`trainer`) and Vulkan (`trainer-gpu`)."""
    name = rel(path)
    stages = {st["alias"]: st for st in dockerfile_stages(instrs)}
    runtime_base = stages.get("runtime", {}).get("image")
    version = workspace_version()
    header = build_commands(path)
    trainer_features = tomllib.loads((ROOT / "trainer" / "Cargo.toml").read_text()).get("features", {})
    for target, feature in TRAINER_TARGETS.items():
        st = stages.get(target)
        if not check(st is not None, f"{name}: target {target} is a stage"):
            continue
        tn = f"{name}: {target}"
        check(st["image"] == runtime_base, f"{tn} is FROM the runtime's base {runtime_base}", st["image"])
        ins = st["instrs"]
        users = [a for _, w, a, _ in ins if w == "USER"]
        u = (users[-1] if users else "0").split(":")[0]
        check(u.isdigit() and int(u) >= 10000, f"{tn} runs as a fixed non-root UID", f"USER {users}")
        ep = [a for _, w, a, _ in ins if w == "ENTRYPOINT"]
        check(ep == ['["air2-train"]'], f"{tn}: ENTRYPOINT air2-train", str(ep))
        copies = [copy_args(a) for _, w, a, _ in ins if w == "COPY"]
        bins = [f.get("from", "") for f, ws in copies if ws and ws[-1] == "/usr/local/bin/air2-train"]
        libs = [f.get("from", "") for f, ws in copies if ws[:1] == ["/out/lib/"] and ws[-1] == "/usr/local/lib/"]
        builder = bins[0].lower() if bins else ""
        check(bool(bins) and libs == bins[:1], f"{tn}: air2-train in /usr/local/bin, ONNX Runtime in /usr/local/lib, both from one builder",
              f"binary from {bins}, libraries from {libs}")
        builds = [a for _, w, a, _ in stages.get(builder, {}).get("instrs", []) if w == "RUN" and "cargo build" in a]
        cargo = builds[0] if builds else ""
        check(re.search(r"-p air2-train(\s|$)", cargo) is not None, f"{tn}: its builder {builder or '?'} builds -p air2-train", cargo)
        m = re.search(r"--features[ =](\S+)", cargo)
        got = m.group(1) if m else ""
        check(got == feature, f"{tn}: built with cargo features [{feature}]", f"`{cargo}` has [{got}]")
        if feature:
            check(all(f in trainer_features for f in feature.split(",")), f"{tn}: trainer/Cargo.toml has the feature {feature}",
                  str(sorted(trainer_features)))
        image = header.get(target, "")
        check(image.endswith(":" + version), f"{name}: the header's build command for {target} tags it {version}", image or "no command")
        if target == "trainer-gpu":
            apt = " ".join(a for _, w, a, _ in ins if w == "RUN" and "apt-get install" in a)
            check(re.search(r"apt-get install -y --no-install-recommends (\S+ )*libvulkan1(\s|$)", apt) is not None
                  and "rm -rf /var/lib/apt/lists/*" in apt,
                  f"{tn}: installs the Vulkan loader (libvulkan1, no recommends, lists removed)", apt)
            env = " ".join(a for _, w, a, _ in ins if w == "ENV")
            m = re.search(r"NVIDIA_DRIVER_CAPABILITIES=(\S+)", env)
            caps = set(m.group(1).strip('"').split(",")) if m else set()
            check({"compute", "utility", "graphics"} <= caps,
                  f"{tn}: NVIDIA_DRIVER_CAPABILITIES has compute,utility,graphics (graphics brings the Vulkan ICD)", env)


# ---------------------------------------------------------------- air2.toml --

def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def default_matches(value, text: str) -> bool:
    t = text.replace("`", "").strip()
    if isinstance(value, bool):
        return t.split()[0] == str(value).lower()
    if isinstance(value, (int, float)):
        return float(t.split()[0]) == float(value)
    if isinstance(value, list):
        return t.startswith("[]") and value == []
    return t.split()[0] == str(value)


def check_config() -> dict:
    path = ROOT / "deploy" / "air2.toml"
    try:
        cfg = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        check(False, "deploy/air2.toml parses", str(e))
        return {}
    check(True, "deploy/air2.toml parses")
    flat = flatten(cfg)
    text = path.read_text()
    doc = service_doc()
    table = config_table(doc)
    check(len(table) > 20, f"{rel(doc)}: Configuration table found", f"{len(table)} rows")
    limits_row = table.pop("limits.*", "")
    for m in re.finditer(r"`(max_[a-z_]+)` ([0-9.e]+)", limits_row):
        table[f"limits.{m.group(1)}"] = m.group(2)
    for key, default in table.items():
        if key in flat:
            want = CONTAINER_OVERRIDES.get(key)
            if want is not None:
                check(flat[key] == want, f"air2.toml: {key} = {flat[key]!r} (container override of {default})")
            else:
                check(default_matches(flat[key], default), f"air2.toml: {key} = {flat[key]!r} is the default ({default})")
        else:
            leaf = key.rsplit(".", 1)[1]
            shown = re.search(rf"^#\s*{re.escape(leaf)}\s*=", text, re.M) is not None
            check(shown and "unset" in default, f"air2.toml: {key} (default {default}) is shown commented out")
    unknown = sorted(set(flat) - set(table))
    check(not unknown, f"air2.toml: no key outside {rel(doc)}'s table", ", ".join(unknown))
    check(flat.get("server.addr", "").startswith("0.0.0.0:") and flat.get("server.metrics_addr", "").startswith("0.0.0.0:"),
          "air2.toml: listens on 0.0.0.0")
    copy = K8S / "base" / "air2.toml"
    check(copy.read_bytes() == path.read_bytes(), f"{rel(copy)} is identical to deploy/air2.toml")
    return flat


# --------------------------------------------------------------- Kubernetes --

class Kustomize:
    """The Kustomize built into kubectl: `kubectl kustomize DIR`, no cluster."""

    def __init__(self, kubectl: str):
        self.kubectl = kubectl
        r = subprocess.run([kubectl, "version", "--client", "-o", "json"], capture_output=True, text=True, timeout=60)
        if r.returncode != 0:
            raise OSError(f"{kubectl} version --client: {(r.stderr or r.stdout).strip()}")
        v = json.loads(r.stdout)
        self.label = f"kubectl {v['clientVersion']['gitVersion']}, kustomize {v.get('kustomizeVersion', '?')}"

    def version(self) -> str:
        return self.label

    def build(self, path: Path) -> str:
        try:
            r = subprocess.run([self.kubectl, "kustomize", str(path)], capture_output=True, text=True, timeout=120)
        except subprocess.TimeoutExpired:
            raise RuntimeError("kubectl kustomize took over 120 s") from None
        if r.returncode != 0:
            raise RuntimeError(kubectl_error(r.stderr or r.stdout) or f"kubectl kustomize exited {r.returncode}")
        return r.stdout


def kubectl_error(text: str) -> str:
    """kubectl's error on one line, without its log prefix (`E1217 ... "command failed" err=`)."""
    text = text.strip()
    m = re.match(r'^[EFWI]\d{4} [\d:.]+\s+\d+ [^\]]+\] "command failed" err=(.*)$', text, re.S)
    if m:
        text = m.group(1)
        if text.startswith('"') and text.endswith('"'):
            try:
                text = json.loads(text)
            except ValueError:
                pass
        elif text.startswith("<") and text.endswith(">"):
            text = text[1:-1]
    return " ".join(line.strip() for line in text.splitlines() if line.strip())


def validate_docs(docs: list[dict], label: str) -> None:
    for d in docs:
        kn = f"{d.get('kind')}/{d.get('metadata', {}).get('name')}"
        for v in KUBE_VERSIONS:
            try:
                kv.validate(d, v, strict=True)
                check(True, f"{label}: {kn} valid for Kubernetes {v} (strict)")
            except kv.ValidationError as e:
                check(False, f"{label}: {kn} valid for Kubernetes {v} (strict)",
                      f"{'.'.join(str(p) for p in e.path)}: {e.message}")
            except kv.SchemaNotFoundError as e:
                check(False, f"{label}: {kn} has a schema in Kubernetes {v}", e.message)


def load_yaml_docs(text: str) -> list[dict]:
    return [d for d in yaml.safe_load_all(text) if d]


def by_kind(docs: list[dict], kind: str) -> list[dict]:
    return [d for d in docs if d.get("kind") == kind]


def check_rendered(name: str, docs: list[dict], drain_s: float) -> None:
    deps = by_kind(docs, "Deployment")
    if not check(len(deps) == 1, f"{name}: one Deployment"):
        return
    dep = deps[0]
    pod = dep["spec"]["template"]["spec"]
    labels = dep["spec"]["template"]["metadata"]["labels"]
    sel = dep["spec"]["selector"]["matchLabels"]
    check(all(labels.get(k) == v for k, v in sel.items()), f"{name}: the Deployment's selector matches its pods")
    c = next(c for c in pod["containers"] if c["name"] == "air2")
    ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
    check(ports == {"grpc": 50051, "metrics": 9090}, f"{name}: container ports grpc 50051, metrics 9090", str(ports))
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        g = c.get(probe, {}).get("grpc", {})
        check(g.get("port") == 50051, f"{name}: {probe} is a native gRPC probe on 50051")
    check(c.get("livenessProbe", {}).get("grpc", {}).get("service", "") == "", f"{name}: liveness checks service \"\"")
    grace = pod.get("terminationGracePeriodSeconds", 30)
    check(grace > drain_s, f"{name}: terminationGracePeriodSeconds {grace} > server.drain_timeout_s {drain_s}")
    check("lifecycle" not in c, f"{name}: no preStop hook (the server drains itself)")
    psc, csc = pod.get("securityContext", {}), c.get("securityContext", {})
    check(psc.get("runAsNonRoot") is True and psc.get("runAsUser", 0) >= 10000, f"{name}: pod runs as non-root UID")
    check(csc.get("readOnlyRootFilesystem") is True and csc.get("allowPrivilegeEscalation") is False
          and csc.get("capabilities", {}).get("drop") == ["ALL"], f"{name}: read-only root, no privilege escalation, all capabilities dropped")
    res = c.get("resources", {})
    check(bool(res.get("requests", {}).get("cpu")) and bool(res.get("limits", {}).get("cpu"))
          and bool(res.get("requests", {}).get("memory")) and bool(res.get("limits", {}).get("memory")),
          f"{name}: CPU and memory requests and limits")
    env = {e["name"]: e for e in c.get("env", [])}
    it = env.get("AIR2__MODELS__INTRA_THREADS", {})
    src = it.get("valueFrom", {}).get("resourceFieldRef", {})
    check(src.get("resource") == "limits.cpu" or it.get("value") == str(res.get("limits", {}).get("cpu")),
          f"{name}: AIR2__MODELS__INTRA_THREADS follows the CPU limit")
    for e in env:
        if e.startswith("AIR2__"):
            check(re.fullmatch(r"AIR2__[A-Z]+__[A-Z0-9_]+", e) is not None, f"{name}: {e} has the AIR2__SECTION__KEY form")
    ann = dep["spec"]["template"]["metadata"].get("annotations", {})
    check(ann.get("prometheus.io/scrape") == "true" and ann.get("prometheus.io/port") == "9090", f"{name}: Prometheus scrape annotations")
    cms = {d["metadata"]["name"]: d for d in by_kind(docs, "ConfigMap")}
    vols = {v["name"]: v for v in pod.get("volumes", [])}
    cmref = vols.get("config", {}).get("configMap", {}).get("name")
    check(cmref in cms and "air2.toml" in cms[cmref].get("data", {}), f"{name}: the config volume is the generated ConfigMap with air2.toml",
          f"{cmref} not in {list(cms)}")
    mounts = {m["mountPath"]: m for m in c.get("volumeMounts", [])}
    check("/etc/air2" in mounts and mounts["/etc/air2"]["name"] == "config", f"{name}: config mounted at /etc/air2")
    if cmref in cms:
        try:
            tomllib.loads(cms[cmref]["data"]["air2.toml"])
            check(True, f"{name}: the ConfigMap's air2.toml parses")
        except tomllib.TOMLDecodeError as e:
            check(False, f"{name}: the ConfigMap's air2.toml parses", str(e))
    svcs = by_kind(docs, "Service")
    check(len(svcs) == 1 and svcs[0]["spec"].get("clusterIP") == "None", f"{name}: one headless Service (clusterIP: None)")
    if svcs:
        s = svcs[0]["spec"]
        check(all(labels.get(k) == v for k, v in s["selector"].items()), f"{name}: the Service selects the pods")
        check({p["targetPort"] for p in s["ports"]} <= set(ports), f"{name}: the Service's target ports are named container ports")
    for pdb in by_kind(docs, "PodDisruptionBudget"):
        ml = pdb["spec"]["selector"]["matchLabels"]
        check(all(labels.get(k) == v for k, v in ml.items()), f"{name}: the PodDisruptionBudget selects the pods")
    for hpa in by_kind(docs, "HorizontalPodAutoscaler"):
        t = hpa["spec"]["scaleTargetRef"]
        check(t["kind"] == "Deployment" and t["name"] == dep["metadata"]["name"], f"{name}: the HPA targets the Deployment")
        check(hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"], f"{name}: HPA min <= max")
    sa = pod.get("serviceAccountName")
    check(sa in {d["metadata"]["name"] for d in by_kind(docs, "ServiceAccount")}, f"{name}: the ServiceAccount exists")
    if name == "overlays/dev":
        check(dep["spec"].get("replicas") == 1 and not by_kind(docs, "HorizontalPodAutoscaler"), f"{name}: 1 replica, no HPA")
        check("AIR2__MODELS__AIR" not in env and "AIR2__MODELS__AIR2" not in env, f"{name}: the built-in models")
    if name == "overlays/prod":
        mp = next((m["mountPath"] for m in c.get("volumeMounts", []) if m["name"] == "models"), None)
        check(mp == "/models" and mounts[mp].get("readOnly") is True, f"{name}: models volume mounted read-only at /models")
        for k in ("AIR2__MODELS__AIR", "AIR2__MODELS__AIR2"):
            vals = env.get(k, {}).get("value", "").split(",")
            check(all(v.startswith("/models/") and v.endswith(".onnx") for v in vals), f"{name}: {k} points into /models", str(vals))
        claim = vols.get("models", {}).get("persistentVolumeClaim", {}).get("claimName")
        check(claim in {d["metadata"]["name"] for d in by_kind(docs, "PersistentVolumeClaim")}, f"{name}: the models claim is part of the overlay")
        check(bool(by_kind(docs, "HorizontalPodAutoscaler")) and "replicas" not in dep["spec"], f"{name}: the HPA owns the replica count")
    if name != "base":
        check(all(d["metadata"].get("namespace") for d in docs), f"{name}: every object has the overlay's namespace")


def check_kubernetes(ks: Kustomize | None, drain_s: float) -> None:
    files = sorted(p for p in K8S.rglob("*.yaml") if p.name != "kustomization.yaml" and "patch" not in p.name and p.name != "hpa-delete.yaml")
    for f in files:
        try:
            docs = load_yaml_docs(f.read_text())
        except yaml.YAMLError as e:
            check(False, f"{rel(f)} parses", str(e))
            continue
        validate_docs(docs, rel(f))
    for f in sorted(K8S.rglob("*.yaml")):
        try:
            load_yaml_docs(f.read_text())
        except yaml.YAMLError as e:
            check(False, f"{rel(f)} parses", str(e))
    base_k = yaml.safe_load((K8S / "base" / "kustomization.yaml").read_text())
    check("hpa-inflight.yaml" not in base_k.get("resources", []), "base: hpa-inflight.yaml is optional (not a base resource)")
    listed = set(base_k.get("resources", [])) | {"hpa-inflight.yaml"}
    on_disk = {p.name for p in (K8S / "base").glob("*.yaml") if p.name != "kustomization.yaml"}
    check(on_disk <= listed, "base: every manifest file is a resource (or the optional HPA)", str(sorted(on_disk - listed)))

    job_docs = load_yaml_docs((K8S / "training" / "examples-job.yaml").read_text())
    job = job_docs[0]
    js = job["spec"]
    check(js.get("completionMode") == "Indexed" and js.get("completions", 0) >= 1 and js.get("parallelism", 0) >= 1,
          "training: an Indexed Job with completions and parallelism")
    ct = js["template"]["spec"]["containers"][0]
    env = {e["name"]: e.get("value") for e in ct.get("env", [])}
    check(env.get("SHARDS") == str(js.get("completions")), "training: SHARDS equals completions", f"{env.get('SHARDS')} vs {js.get('completions')}")
    script = ct["command"][-1]
    check("JOB_COMPLETION_INDEX" in script and "air2-train examples" in script and "/shards/part-$i" in script,
          "training: the wrapper runs air2-train examples per index into /shards/part-$i")
    r = subprocess.run(["sh", "-n", "-c", script], capture_output=True, text=True)
    check(r.returncode == 0, "training: the wrapper is valid POSIX sh (sh -n)", r.stderr.strip())
    check_train_job(job, ks)

    if ks is None:
        check(False, "kustomize build", "no kubectl (set AIR2_KUBECTL or put kubectl on the PATH; scripts/check-deploy.sh says how to install it)")
        return
    OUT.mkdir(parents=True, exist_ok=True)
    for o in OVERLAYS:
        try:
            text = ks.build(K8S / o)
        except RuntimeError as e:
            check(False, f"kustomize build {o}", str(e))
            continue
        check(True, f"kustomize build {o} ({ks.version()})")
        (OUT / f"rendered-{o.replace('/', '-')}.yaml").write_text(text)
        docs = load_yaml_docs(text)
        validate_docs(docs, f"kustomize build {o}")
        check_rendered(o, docs, drain_s)


def struct_fields(src: str, struct: str) -> set[str]:
    """The field names of `pub struct NAME { ... }` in Rust source."""
    m = re.search(r"pub struct " + re.escape(struct) + r" \{(.*?)^\}", src, re.S | re.M)
    return set(re.findall(r"^\s*pub (\w+):", m.group(1), re.M)) if m else set()


def under(path: str, mount: str | None) -> bool:
    return bool(mount) and os.path.normpath(path).startswith(mount.rstrip("/") + "/")


def check_train_job(examples: dict, ks: Kustomize | None) -> None:
    """training/train-air-job.yaml: train-air on one GPU, resumable."""
    f = K8S / "training" / "train-air-job.yaml"
    name = "training/train-air"
    if not check(f.exists(), f"{name}: {rel(f)} exists"):
        return
    try:
        docs = load_yaml_docs(f.read_text())
    except yaml.YAMLError as e:
        check(False, f"{name}: parses", str(e))
        return
    check(True, f"{name}: parses ({len(docs)} objects)")
    kinds = sorted(d.get("kind", "?") for d in docs)
    if not check(kinds == ["ConfigMap", "Job", "PersistentVolumeClaim"], f"{name}: one ConfigMap, one PersistentVolumeClaim, one Job", str(kinds)):
        return
    cm, pvc, job = (by_kind(docs, k)[0] for k in ("ConfigMap", "PersistentVolumeClaim", "Job"))
    check(pvc["spec"].get("accessModes") == ["ReadWriteOnce"], f"{name}: the run PVC is ReadWriteOnce", str(pvc["spec"].get("accessModes")))
    js = job["spec"]
    pod = js["template"]["spec"]
    check(js.get("completions", 1) == 1 and js.get("parallelism", 1) == 1 and "completionMode" not in js,
          f"{name}: one pod (completions 1, parallelism 1)")
    rp = pod.get("restartPolicy")
    check(rp in ("Never", "OnFailure") and js.get("backoffLimit", 6) >= 1,
          f"{name}: a failed pod is retried (restartPolicy {rp}, backoffLimit {js.get('backoffLimit', 6)})")
    if "podFailurePolicy" in js:
        rules = js["podFailurePolicy"].get("rules", [])
        ignores = any(r.get("action") == "Ignore" and any(
            c.get("type") == "DisruptionTarget" and c.get("status") == "True" for c in r.get("onPodConditions", [])) for r in rules)
        check(rp == "Never" and ignores, f"{name}: podFailurePolicy does not count preemption (DisruptionTarget) against backoffLimit")
    cts = pod.get("containers", [])
    if not check(len(cts) == 1, f"{name}: one container", str(len(cts))):
        return
    c = cts[0]
    res = c.get("resources", {})
    lim, req = res.get("limits", {}), res.get("requests", {})
    gpu = lim.get("nvidia.com/gpu")
    check(str(gpu) == "1" and str(req.get("nvidia.com/gpu", gpu)) == "1", f"{name}: limits nvidia.com/gpu: 1", f"limits {gpu!r}, requests {req.get('nvidia.com/gpu')!r}")
    check(all(lim.get(k) and req.get(k) for k in ("cpu", "memory")), f"{name}: CPU and memory requests and limits")
    tol = pod.get("tolerations", [])
    check(any(t.get("key") == "nvidia.com/gpu" and t.get("effect") in ("NoSchedule", None) and t.get("operator") in ("Exists", "Equal")
              for t in tol), f"{name}: tolerates the nvidia.com/gpu NoSchedule taint", str(tol))
    env = {e["name"]: e.get("value", "") for e in c.get("env", [])}
    if "NVIDIA_DRIVER_CAPABILITIES" in env:
        check("graphics" in env["NVIDIA_DRIVER_CAPABILITIES"].split(","), f"{name}: NVIDIA_DRIVER_CAPABILITIES has graphics (the Vulkan ICD)",
              env["NVIDIA_DRIVER_CAPABILITIES"])

    cmd = [*c.get("command", []), *c.get("args", [])]
    check(cmd[:2] == ["air2-train", "train-air"] and "--resume" in cmd, f"{name}: runs `air2-train train-air ... --resume`", " ".join(cmd))

    mounts = {m["name"]: m for m in c.get("volumeMounts", [])}
    vols = {v["name"]: v for v in pod.get("volumes", [])}

    def mount_of(pred) -> dict:
        return next((mounts[n] for n, v in vols.items() if n in mounts and pred(v)), {})

    ex_pod = examples["spec"]["template"]["spec"]
    ex_ct = ex_pod["containers"][0]
    ex_vol = next((m["name"] for m in ex_ct.get("volumeMounts", []) if m["mountPath"] == "/shards"), None)
    ex_claim = next((v.get("persistentVolumeClaim", {}).get("claimName") for v in ex_pod.get("volumes", []) if v["name"] == ex_vol), None)
    shards = mount_of(lambda v: v.get("persistentVolumeClaim", {}).get("claimName") == ex_claim)
    shards_path = shards.get("mountPath")
    check(bool(shards), f"{name}: mounts the examples Job's shards claim {ex_claim}")
    check(shards.get("readOnly") is True and vols.get(shards.get("name"), {}).get("persistentVolumeClaim", {}).get("readOnly") is True,
          f"{name}: the shards are mounted read-only (mount and claim)")
    run = mount_of(lambda v: v.get("persistentVolumeClaim", {}).get("claimName") == pvc["metadata"]["name"])
    run_path = run.get("mountPath")
    check(bool(run) and not run.get("readOnly"), f"{name}: the run PVC {pvc['metadata']['name']} is mounted read-write", str(run))
    conf = mount_of(lambda v: v.get("configMap", {}).get("name") == cm["metadata"]["name"])
    conf_path = cmd[cmd.index("--config") + 1] if "--config" in cmd[:-1] else ""
    key = os.path.relpath(conf_path, conf.get("mountPath", "/")) if conf_path else ""
    ok = under(conf_path, conf.get("mountPath")) and key in cm.get("data", {})
    check(ok, f"{name}: --config {conf_path} is the ConfigMap's {key or '?'}", f"ConfigMap mounted at {conf.get('mountPath')}, keys {list(cm.get('data', {}))}")

    psc, csc = pod.get("securityContext", {}), c.get("securityContext", {})
    check(psc.get("runAsNonRoot") is True and psc.get("runAsUser", 0) >= 10000, f"{name}: pod runs as non-root UID")
    check(csc.get("readOnlyRootFilesystem") is True and csc.get("allowPrivilegeEscalation") is False
          and csc.get("capabilities", {}).get("drop") == ["ALL"], f"{name}: read-only root, no privilege escalation, all capabilities dropped")
    tmp = mounts.get(next((n for n, v in vols.items() if "emptyDir" in v and mounts.get(n, {}).get("mountPath") == "/tmp"), ""))
    check(tmp is not None, f"{name}: /tmp is an emptyDir (the root is read-only)")
    writable = [m["mountPath"] for m in mounts.values() if not m.get("readOnly")]
    if "XDG_CACHE_HOME" in env:
        check(any(under(env["XDG_CACHE_HOME"], w) for w in writable), f"{name}: XDG_CACHE_HOME {env['XDG_CACHE_HOME']} is on a writable mount")

    image = c.get("image", "")
    version = workspace_version()
    ex_image = ex_ct.get("image", "")
    repo, _, tag = image.rpartition(":")
    ex_repo, _, ex_tag = ex_image.rpartition(":")
    check(tag == version == ex_tag, f"{name}: image tag {tag} is the workspace version {version}, as the examples Job's ({ex_image})")
    check(repo == ex_repo + "-gpu", f"{name}: image {repo} is the examples Job's {ex_repo} + -gpu")
    built = build_commands(ROOT / "Dockerfile").get("trainer-gpu", "")
    check(bool(built) and image.rsplit("/", 1)[-1] == built.rsplit("/", 1)[-1],
          f"{name}: the image is the Dockerfile's trainer-gpu target", f"{image} vs `docker build --target trainer-gpu -t {built}`")

    # The config: what train-air reads (TrainConfig has deny_unknown_fields).
    try:
        cfg = tomllib.loads(cm.get("data", {}).get(key, ""))
        check(True, f"{name}: the ConfigMap's {key} parses as TOML")
    except tomllib.TOMLDecodeError as e:
        check(False, f"{name}: the ConfigMap's {key} parses as TOML", str(e))
        return
    fields = struct_fields((ROOT / "trainer" / "src" / "train.rs").read_text(), "TrainConfig")
    if check(bool(fields), f"{name}: TrainConfig's fields found in trainer/src/train.rs"):
        unknown = sorted(set(cfg) - fields)
        check(not unknown, f"{name}: every key of {key} is a TrainConfig field", ", ".join(unknown))
    dev = str(cfg.get("device", ""))
    check(all(d.strip().startswith("vulkan") for d in dev.split(",")), f"{name}: device {dev!r} is Vulkan")
    out = str(cfg.get("out", ""))
    check(under(out, run_path), f"{name}: out {out!r} is on the run PVC ({run_path})")
    sh = cfg.get("shards", [])
    check(bool(sh) and all(under(str(p), shards_path) for p in sh), f"{name}: every shards entry is under the read-only {shards_path}", str(sh))
    n = examples["spec"].get("completions", 0)
    want = [f"/shards/part-{i}" for i in range(n)]
    check([os.path.normpath(str(p)) for p in sh] == want, f"{name}: shards are the examples Job's {n} parts /shards/part-0..{n - 1}",
          f"{len(sh)} entries")
    anchors = str(cfg.get("anchors", ""))
    check(under(anchors, shards_path) or under(anchors, run_path), f"{name}: anchors {anchors!r} is on the shards or run volume")
    steps, every = cfg.get("steps", 200), cfg.get("checkpoint_every", 50)
    check(isinstance(every, int) and isinstance(steps, int) and 0 < every <= steps, f"{name}: 0 < checkpoint_every ({every}) <= steps ({steps})")

    # kubectl's own reading of the file: `kubectl kustomize` of a folder that
    # lists it (no cluster), as for the base and overlays, then the schemas.
    if ks is not None:
        d = OUT / "train-air-job"
        d.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, d / f.name)
        (d / "kustomization.yaml").write_text(f"apiVersion: kustomize.config.k8s.io/v1beta1\nkind: Kustomization\nresources:\n  - {f.name}\n")
        try:
            rendered = load_yaml_docs(ks.build(d))
        except RuntimeError as e:
            check(False, f"{name}: kubectl kustomize reads it", str(e))
            return
        key_of = lambda x: (x.get("kind"), x["metadata"]["name"])  # noqa: E731
        same = sorted(rendered, key=key_of) == sorted(docs, key=key_of)
        check(same, f"{name}: kubectl kustomize reads it unchanged ({ks.version()})")
        validate_docs(rendered, f"kubectl kustomize {name}")


# ------------------------------------------------------------------ compose --

def image_pinned(image: str) -> bool:
    name = image.split("@")[0]
    tag = name.rsplit("/", 1)[-1]
    return ":" in tag and not tag.endswith(":latest")


def check_compose(metrics_port: int) -> None:
    d = ROOT / "deploy" / "compose"
    f = d / "docker-compose.yml"
    try:
        c = yaml.safe_load(f.read_text())
    except yaml.YAMLError as e:
        check(False, f"{rel(f)} parses", str(e))
        return
    check(True, f"{rel(f)} parses")
    svcs = c.get("services", {})
    check({"air2", "prometheus", "grafana"} <= set(svcs), "compose: services air2, prometheus, grafana", str(list(svcs)))
    for n, s in svcs.items():
        if "image" in s:
            check(image_pinned(s["image"]), f"compose: {n} image {s['image']} is pinned")
        for v in s.get("volumes", []):
            src = v.split(":")[0] if isinstance(v, str) else v.get("source", "")
            if src.startswith("."):
                check((d / src).exists(), f"compose: {n} mounts {src}, which exists")
        for p in s.get("ports", []):
            check(re.fullmatch(r"\d+:\d+", str(p)) is not None, f"compose: {n} port {p} is HOST:CONTAINER")
    a = svcs.get("air2", {})
    b = a.get("build", {})
    ctx = (d / b.get("context", ".")).resolve()
    dockerfile = ctx / b.get("dockerfile", "Dockerfile")
    check(dockerfile.exists(), "compose: air2's build context has its Dockerfile")
    if dockerfile.exists() and b.get("target"):
        check(re.search(rf"^FROM .* AS {re.escape(b['target'])}$", dockerfile.read_text(), re.M | re.I) is not None,
              f"compose: build target {b['target']} is a Dockerfile stage")
    cports = {str(p).split(":")[1] for p in a.get("ports", [])}
    check({"50051", str(metrics_port)} <= cports, f"compose: air2 publishes gRPC 50051 and metrics {metrics_port}", str(cports))
    check(svcs.get("air2", {}).get("read_only") is True, "compose: air2 runs with a read-only root")
    try:
        prom = yaml.safe_load((d / "prometheus.yml").read_text())
        check(True, "compose: prometheus.yml parses")
        targets = [t for sc in prom.get("scrape_configs", []) for g in sc.get("static_configs", []) for t in g.get("targets", [])]
        check(f"air2:{metrics_port}" in targets, f"compose: Prometheus scrapes air2:{metrics_port}", str(targets))
    except yaml.YAMLError as e:
        check(False, "compose: prometheus.yml parses", str(e))
    ds_uid = None
    for pf in sorted((d / "grafana" / "provisioning").rglob("*.yml")):
        try:
            y = yaml.safe_load(pf.read_text())
            check(isinstance(y, dict) and y.get("apiVersion") == 1, f"compose: {rel(pf)} parses (apiVersion 1)")
            for ds in y.get("datasources", []):
                ds_uid = ds.get("uid")
                check(ds.get("url") == "http://prometheus:9090", f"compose: Grafana datasource {ds.get('name')} points at the prometheus service")
            for pr in y.get("providers", []):
                path = pr.get("options", {}).get("path")
                mounted = any(str(v).endswith(":" + path + ":ro") or str(v).endswith(":" + path) for v in svcs["grafana"].get("volumes", []))
                check(mounted, f"compose: Grafana dashboard folder {path} is mounted")
        except yaml.YAMLError as e:
            check(False, f"compose: {rel(pf)} parses", str(e))
    check(ds_uid == "prometheus", "compose: the datasource uid is the dashboard's default (prometheus)")


# ---------------------------------------------------------------- dashboard --

def check_dashboard() -> None:
    f = ROOT / "deploy" / "compose" / "grafana" / "dashboards" / "air2.json"
    try:
        dash = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        check(False, f"{rel(f)} is valid JSON", str(e))
        return
    check(True, f"{rel(f)} is valid JSON")
    metrics = telemetry_metrics()
    check(len(metrics) >= 7, "the service's metric names found in src/service/telemetry.rs", str(metrics))
    doc = service_doc()
    doc_text = doc.read_text()
    for m in metrics:
        check(f"`{m}" in doc_text, f"{rel(doc)} lists metric {m}")
    panels = dash.get("panels", [])
    ids = [p["id"] for p in panels]
    check(len(ids) == len(set(ids)), "dashboard: panel ids are unique")
    check(dash.get("uid") and dash.get("title"), "dashboard: has uid and title")
    used = set()
    exprs = []
    for p in panels:
        for t in p.get("targets", []):
            exprs.append((p["title"], t.get("expr", "")))
    for title, e in exprs:
        bal = all(e.count(a) == e.count(b) for a, b in ("()", "{}", "[]"))
        check(bool(e) and bal, f"dashboard: '{title}' query is balanced", e)
        for name in re.findall(r"\b(air2_[a-z0-9_]+)", e):
            base, suffix = name, ""
            for s in ("_bucket", "_sum", "_count"):
                if name.endswith(s) and name[: -len(s)] in metrics:
                    base, suffix = name[: -len(s)], s
            kind = metrics.get(base)
            ok = kind is not None and (suffix == "" or kind == "histogram") and (kind != "histogram" or suffix != "")
            check(ok, f"dashboard: '{title}' uses {name}, an exported {kind or '?'}{' series' if suffix else ''}")
            used.add(base)
        if "histogram_quantile" in e:
            check("_bucket" in e and "le" in e, f"dashboard: '{title}' quantile is over _bucket by le")
    want = {"air2_requests_total", "air2_request_duration_seconds", "air2_stage_duration_seconds", "air2_batch_size",
            "air2_in_flight_requests", "air2_queued_requests"}
    check(want <= used, "dashboard: covers requests by code, latency, stages, batch size, in-flight and queued", str(sorted(want - used)))
    titles = " ".join(p.get("title", "") for p in panels)
    check("p50" in titles and "p99" in titles, "dashboard: p50 and p99 latency panels")


# --------------------------------------------------------------------- main --

def main() -> int:
    hadolint = os.environ.get("AIR2_HADOLINT", "hadolint")
    for df in [ROOT / "Dockerfile", *sorted(ROOT.glob("*/Dockerfile"))]:
        if df.exists():
            check_dockerfile(df, hadolint)
    flat = check_config()
    drain = float(flat.get("server.drain_timeout_s", 20))
    metrics_port = int(str(flat.get("server.metrics_addr", "0.0.0.0:9090")).rsplit(":", 1)[1])
    kubectl = os.environ.get("AIR2_KUBECTL") or shutil.which("kubectl")
    ks = None
    if kubectl:
        try:
            ks = Kustomize(kubectl)
        except (OSError, ValueError, KeyError, subprocess.TimeoutExpired) as e:
            check(False, f"kubectl ({kubectl}) runs and reports its version", str(e))
    check_kubernetes(ks, drain)
    check_compose(metrics_port)
    check_dashboard()
    failed = sum(1 for ok, _ in results if not ok)
    print(f"check-deploy: {len(results) - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
