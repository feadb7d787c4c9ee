#!/usr/bin/env python3
"""Offline checks of the deployment files (run through scripts/check-deploy.sh).

Every check prints `ok`, `FAIL` or `skip` with a name; the last line is
`check-deploy: N passed, N failed[, N skipped]`, and the exit status is 1 when anything failed.

What it checks:
  Dockerfile   stages, the build steps call the CI scripts (scripts/setup-venv.sh,
               scripts/build.sh --release) which .ci/run also reaches, every COPY source exists
               and is not excluded by .dockerignore, non-root USER, HEALTHCHECK via gRPC health,
               LD_LIBRARY_PATH covers the wheel's nvidia/*/lib dirs, hadolint.
  Kubernetes   every overlay renders (kubectl kustomize), every object validates against the
               Kubernetes JSON schemas (kubernetes-validate, strict, several versions) or, for the
               Prometheus Operator CRDs, against deploy/k8s/schemas; then cross-references:
               selectors, ports, probes, drain timing, config keys, GPU requests, HPA <-> adapter.
  Prometheus   promtool check rules / check config / test rules, metric names, the fill rules
               divide by the limits the server exports (cvp_max_queue, cvp_max_batch_factors),
               not by constants; PrometheusRule == deploy/prometheus/rules.
  Grafana      the dashboard JSON parses and uses only documented metric names.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
PROM = DEPLOY / "prometheus"

# server.toml: keys every deployment sets explicitly ...
REQUIRED_TOML_KEYS = {"listen", "metrics_listen", "bundle", "device", "drain_grace_seconds",
                      "max_queue", "max_batch_factors"}
# ... of which these are limits the server refuses below 1 (server/src/config.rs) and exports as
# gauges, which the fill recording rules divide by.
LIMIT_KEYS = {"max_queue": "cvp_max_queue", "max_batch_factors": "cvp_max_batch_factors"}
FILL_RULES = {"instance:cvp_queue_fill:ratio": "cvp_max_queue",
              "instance:cvp_batch_fill:ratio_rate5m": "cvp_max_batch_factors",
              "job:cvp_batch_fill:ratio_rate5m": "cvp_max_batch_factors"}


def server_options() -> tuple[set[str], dict[str, str]]:
    """Keys the server's TOML accepts and CVP_* env var -> key, read from server/src/config.rs
    (ServerArgs: `#[arg(long, env = "CVP_X")] pub x: Option<..>`; the file denies unknown keys).
    Falls back to the documented set when the source is not there."""
    src = ROOT / "server/src/config.rs"
    keys, env = set(REQUIRED_TOML_KEYS), {
        "CVP_LISTEN": "listen", "CVP_METRICS_LISTEN": "metrics_listen", "CVP_BUNDLE": "bundle",
        "CVP_DEVICE": "device", "CVP_DRAIN_GRACE_SECONDS": "drain_grace_seconds"}
    if src.exists():
        text = src.read_text()
        m = re.search(r"pub struct ServerArgs\s*\{(.*?)\n\}", text, re.S)
        if m:
            body = m.group(1)
            for fm in re.finditer(r'((?:#\[[^\n]*\]\s*)*)pub (\w+)\s*:', body):
                attrs, field = fm.group(1), fm.group(2)
                if "serde(skip)" in attrs:
                    continue
                keys.add(field)
                em = re.search(r'env\s*=\s*"(CVP_\w+)"', attrs)
                if em:
                    env[em.group(1)] = field
    return keys, env


SERVER_TOML_KEYS, ENV_TO_KEY = server_options()
CI_SCRIPTS = ("scripts/setup-venv.sh", "scripts/build.sh")
# Series Prometheus itself makes for every target.
PROMETHEUS_SYNTHETIC = {"up", "scrape_duration_seconds", "scrape_samples_scraped"}
JOB = "cvp-server"


class Results:
    def __init__(self) -> None:
        self.passed = self.failed = self.skipped = 0

    def ok(self, name: str, detail: str = "") -> None:
        self.passed += 1
        print(f"ok    {name}" + (f"  ({detail})" if detail else ""))

    def fail(self, name: str, detail: str) -> None:
        self.failed += 1
        print(f"FAIL  {name}")
        for line in str(detail).rstrip().splitlines():
            print(f"        {line}")

    def skip(self, name: str, why: str) -> None:
        self.skipped += 1
        print(f"skip  {name}  ({why})")

    def check(self, name: str, problems: list[str], detail: str = "") -> bool:
        if problems:
            self.fail(name, "\n".join(problems))
            return False
        self.ok(name, detail)
        return True


R = Results()


def run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


def rel(p: Path) -> str:
    try:
        return str(p.relative_to(ROOT))
    except ValueError:
        return str(p)


# ---------------------------------------------------------------------------------------------
# docs/operations.md: the metric names
# ---------------------------------------------------------------------------------------------
def documented_metrics() -> dict[str, str]:
    text = (ROOT / "docs/operations.md").read_text()
    metrics = {}
    for m in re.finditer(r"^\|\s*`(cvp_[a-z0-9_]+)`\s*\|\s*([^|]+?)\s*\|", text, re.M):
        metrics[m.group(1)] = m.group(2).split()[0].lower()  # counter / histogram / gauge
    return metrics


# ---------------------------------------------------------------------------------------------
# PromQL: the metric names an expression selects (no full parser; enough for our expressions)
# ---------------------------------------------------------------------------------------------
PROMQL_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and",
                   "or", "unless", "offset", "inf", "nan", "atan2"}


def promql_metric_names(expr: str) -> set[str]:
    e = expr
    e = re.sub(r"<<[^>]*>>", " ", e)  # prometheus-adapter templates
    e = re.sub(r'"(?:[^"\\]|\\.)*"', " ", e)
    e = re.sub(r"'(?:[^'\\]|\\.)*'", " ", e)
    e = re.sub(r"`[^`]*`", " ", e)
    e = re.sub(r"\$\{[^}]*\}|\$\w+", " ", e)  # Grafana variables
    e = re.sub(r"\{[^}]*\}", " ", e)  # label matchers
    # Grafana label_values(metric{...}, label): only the first argument is a selector.
    e = re.sub(r"label_values\(\s*([^,()]*?)\s*,\s*\w+\s*\)", r" \1 ", e)
    e = re.sub(r"\[[^\]]*\]", " ", e)  # ranges / subqueries
    e = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", e)
    e = re.sub(r"\boffset\s+\S+", " ", e)
    names = set()
    for m in re.finditer(r"(?<![\w.:])([a-zA-Z_:][\w:]*)(\s*\()?", e):
        name, call = m.group(1), m.group(2)
        if call or name.lower() in PROMQL_KEYWORDS:
            continue
        names.add(name)
    return names


def check_metric_names(where: str, exprs: list[str], documented: dict[str, str],
                       recorded: set[str]) -> list[str]:
    problems = []
    for expr in exprs:
        for name in sorted(promql_metric_names(expr)):
            if name in PROMETHEUS_SYNTHETIC or name in recorded:
                continue
            if name in documented:
                if documented[name] == "histogram":
                    problems.append(f"{where}: histogram {name} used without _bucket/_sum/_count: {expr}")
                continue
            base = re.sub(r"_(bucket|sum|count)$", "", name)
            if base != name and documented.get(base) == "histogram":
                continue
            if ":" in name:
                problems.append(f"{where}: recording rule {name} is not defined in deploy/prometheus/rules")
            else:
                problems.append(f"{where}: metric {name} is not in docs/operations.md")
    return problems


# ---------------------------------------------------------------------------------------------
# Dockerfile
# ---------------------------------------------------------------------------------------------
def parse_dockerfile(path: Path) -> list[tuple[int, str, str]]:
    """[(line, INSTRUCTION, arguments)] with continuations joined and comments dropped."""
    out, buf, start = [], "", 0
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.rstrip()
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if buf and line.lstrip().startswith("#"):
            continue
        if not buf:
            start = n
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        instr, _, args = buf.strip().partition(" ")
        out.append((start, instr.upper(), args.strip()))
        buf = ""
    return out


def dockerignore_patterns() -> list[tuple[bool, str]]:
    path = ROOT / ".dockerignore"
    pats = []
    if path.exists():
        for line in path.read_text().splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            neg = line.startswith("!")
            pat = line[1:] if neg else line
            pats.append((neg, pat.strip("/")))
    return pats


def dockerignored(relpath: str, pats: list[tuple[bool, str]]) -> bool:
    """Docker's rule: the last matching pattern wins; a pattern matching a parent excludes it."""
    parts = relpath.strip("/").split("/")
    excluded = False
    for neg, pat in pats:
        for i in range(1, len(parts) + 1):
            prefix = "/".join(parts[:i])
            if fnmatch.fnmatchcase(prefix, pat) or (pat.startswith("**/") and (
                    fnmatch.fnmatchcase(prefix, pat[3:]) or fnmatch.fnmatchcase(prefix.split("/")[-1], pat[3:]))):
                excluded = not neg
                break
    return excluded


def scripts_reached(start: Path, seen: set[Path] | None = None) -> set[str]:
    """Repo scripts a shell script calls, followed transitively."""
    seen = seen if seen is not None else set()
    if start in seen or not start.is_file():
        return set()
    seen.add(start)
    found = set()
    for m in re.finditer(r"(?:^|[\s\"'/=(;&|])((?:scripts|deploy|\.ci)/[\w./-]+\.(?:sh|py)|\.ci/run)\b",
                         start.read_text(errors="replace")):
        p = m.group(1)
        found.add(p)
        found |= scripts_reached(ROOT / p, seen)
    return found


def check_dockerfile(hadolint: str | None, site_packages: Path | None) -> None:
    df = ROOT / "Dockerfile"
    if not df.exists():
        R.fail("dockerfile: exists", "no Dockerfile at the repo root")
        return
    instrs = parse_dockerfile(df)
    stages: list[dict] = []
    for line, ins, args in instrs:
        if ins == "FROM":
            m = re.match(r"(?:--platform=\S+\s+)?(\S+)(?:\s+AS\s+(\S+))?", args, re.I)
            stages.append({"line": line, "image": m.group(1), "name": (m.group(2) or "").lower(),
                           "instrs": []})
        elif stages:
            stages[-1]["instrs"].append((line, ins, args))
    names = [s["name"] for s in stages]
    R.check("dockerfile: stages builder, client, runtime (runtime last = default target)",
            [] if names[-1:] == ["runtime"] and {"builder", "client"} <= set(names)
            else [f"stages are {names}"])

    by_name = {s["name"]: s for s in stages}
    builder_runs = " ".join(a for _, i, a in by_name.get("builder", {"instrs": []})["instrs"] if i == "RUN")
    problems = []
    if not re.search(r"(^|[\s/])scripts/setup-venv\.sh\b", builder_runs):
        problems.append("builder does not RUN scripts/setup-venv.sh")
    if not re.search(r"(^|[\s/])scripts/build\.sh\s+--release\b", builder_runs):
        problems.append("builder does not RUN scripts/build.sh --release")
    R.check("dockerfile: builder runs scripts/setup-venv.sh and scripts/build.sh --release", problems)

    ci = ROOT / ".ci/run"
    if not ci.exists():
        R.fail("dockerfile: CI runs the same set-up and build scripts", ".ci/run does not exist")
    else:
        reached = scripts_reached(ci)
        missing = [s for s in CI_SCRIPTS if s not in reached]
        R.check("dockerfile: CI runs the same set-up and build scripts",
                [f".ci/run never reaches {s}" for s in missing],
                "via .ci/run: " + ", ".join(sorted(s for s in reached if s in CI_SCRIPTS)))

    pats = dockerignore_patterns()
    problems, n = [], 0
    for s in stages:
        for line, ins, args in s["instrs"]:
            if ins not in ("COPY", "ADD"):
                continue
            try:
                words = shlex.split(args)
            except ValueError as e:
                problems.append(f"line {line}: cannot parse {ins} {args}: {e}")
                continue
            if words and words[0].startswith("["):
                words = json.loads(args)
            opts = [w for w in words if w.startswith("--")]
            paths = [w for w in words if not w.startswith("--")]
            srcs = paths[:-1]
            frm = next((o.split("=", 1)[1] for o in opts if o.startswith("--from=")), None)
            for src in srcs:
                n += 1
                if frm is not None:
                    if frm.lower() not in names[:stages.index(s)]:
                        problems.append(f"line {line}: COPY --from={frm}: no earlier stage of that name")
                    continue
                if re.match(r"^[a-z]+://", src):
                    problems.append(f"line {line}: {ins} from a URL is not allowed: {src}")
                    continue
                if src in (".", "./"):
                    continue
                if not list(ROOT.glob(src)):
                    problems.append(f"line {line}: COPY source {src} does not exist in the repo")
                elif dockerignored(src, pats):
                    problems.append(f"line {line}: COPY source {src} is excluded by .dockerignore")
    R.check("dockerfile: every COPY source exists and is in the build context", problems,
            f"{n} sources")

    # What the builder's `COPY . .` must bring: the workspace, the scripts, the demo bundle.
    needed = ["Cargo.toml", "Cargo.lock", "scripts/env.sh", "scripts/setup-venv.sh",
              "scripts/build.sh", "deploy/docker/stage-runtime.sh", "deploy/docker/server.toml",
              "bundles/demo/bundle.toml"]
    try:
        ws = tomllib.loads((ROOT / "Cargo.toml").read_text()).get("workspace", {})
        needed += [f"{m}/Cargo.toml" for m in ws.get("members", [])]
    except (OSError, tomllib.TOMLDecodeError) as e:
        problems.append(f"Cargo.toml: {e}")
    problems = []
    for p in needed:
        if not (ROOT / p).exists():
            problems.append(f"{p} does not exist (the image build needs it)")
        elif dockerignored(p, pats):
            problems.append(f"{p} is excluded by .dockerignore (the image build needs it)")
    for p in ("target/release/cvp-server", ".venv/bin/python", ".git/HEAD"):
        if not dockerignored(p, pats):
            problems.append(f".dockerignore does not exclude {p.split('/')[0]}/")
    R.check("dockerfile: build context has the workspace, scripts and demo bundle; excludes target, .venv, .git",
            problems)

    problems = []
    for name in ("client", "runtime"):
        st = by_name.get(name)
        if not st:
            continue
        users = [a for _, i, a in st["instrs"] if i == "USER"]
        if not users:
            problems.append(f"stage {name}: no USER")
        elif users[-1].split(":")[0] in ("0", "root"):
            problems.append(f"stage {name}: last USER is root")
        elif not re.fullmatch(r"[1-9]\d*(:\d+)?", users[-1]):
            problems.append(f"stage {name}: USER {users[-1]} is not numeric (runAsNonRoot cannot verify names)")
    rt = by_name.get("runtime", {"instrs": []})["instrs"]
    hc = [a for _, i, a in rt if i == "HEALTHCHECK"]
    if not hc or "cvp-client health" not in hc[-1]:
        problems.append("runtime: HEALTHCHECK does not use `cvp-client health` (gRPC health)")
    ep = " ".join(a for _, i, a in rt if i == "ENTRYPOINT")
    if "cvp-server" not in ep:
        problems.append("runtime: ENTRYPOINT is not cvp-server")
    exposed = " ".join(a for _, i, a in rt if i == "EXPOSE").split()
    for port in ("50051", "9400"):
        if port not in exposed:
            problems.append(f"runtime: port {port} not EXPOSEd")
    client = by_name.get("client", {"instrs": []})["instrs"]
    if any(re.search(r"torch|/opt/cvp/lib|/opt/nvidia|\.venv", a) for _, i, a in client if i in ("COPY", "ADD")):
        problems.append("client: copies libtorch/CUDA files; the client image must not have them")
    R.check("dockerfile: non-root USER, gRPC HEALTHCHECK, entrypoint, ports, client has no libtorch",
            problems)

    # The image's baked server.toml
    problems = []
    try:
        cfg = tomllib.loads((DEPLOY / "docker/server.toml").read_text())
        problems += [f"deploy/docker/server.toml: unknown key {k}" for k in set(cfg) - SERVER_TOML_KEYS]
        problems += [f"deploy/docker/server.toml: missing key {k}" for k in REQUIRED_TOML_KEYS - set(cfg)]
        if cfg.get("listen", "").rsplit(":", 1)[-1] != "50051":
            problems.append("deploy/docker/server.toml: listen port is not 50051 (HEALTHCHECK default)")
        if cfg.get("metrics_listen", "").rsplit(":", 1)[-1] != "9400":
            problems.append("deploy/docker/server.toml: metrics port is not 9400 (EXPOSE)")
        if not str(cfg.get("bundle", "")).startswith("/opt/cvp/bundles/"):
            problems.append("deploy/docker/server.toml: bundle is not under /opt/cvp/bundles")
        problems += limit_problems(cfg, "deploy/docker/server.toml")
    except (OSError, tomllib.TOMLDecodeError) as e:
        problems.append(f"deploy/docker/server.toml: {e}")
    R.check("dockerfile: baked /etc/cvp/server.toml is valid", problems)

    env = " ".join(a for _, i, a in rt if i == "ENV")
    m = re.search(r"LD_LIBRARY_PATH=(\S+)", env)
    llp = m.group(1).split(":") if m else []
    if not m:
        R.fail("dockerfile: LD_LIBRARY_PATH covers libtorch and the wheel's CUDA libraries",
               "runtime sets no LD_LIBRARY_PATH")
    elif site_packages is None or not (site_packages / "nvidia").is_dir():
        ok = "/opt/cvp/lib" in llp
        if ok:
            R.skip("dockerfile: LD_LIBRARY_PATH covers the wheel's CUDA libraries",
                   "no local .venv with torch to compare the nvidia/*/lib dirs with")
        else:
            R.fail("dockerfile: LD_LIBRARY_PATH covers libtorch", "no /opt/cvp/lib in it")
    else:
        want = ["/opt/cvp/lib"] + [f"/opt/nvidia/{d.parent.name}/lib"
                                   for d in sorted((site_packages / "nvidia").glob("*/lib")) if d.is_dir()]
        R.check("dockerfile: LD_LIBRARY_PATH covers libtorch and the wheel's CUDA libraries",
                [f"LD_LIBRARY_PATH lacks {w}" for w in want if w not in llp],
                f"{len(want)} dirs from {rel(site_packages)}")

    if hadolint:
        cfg = DEPLOY / "docker/hadolint.yaml"
        cmd = [hadolint, "--no-color"] + (["--config", str(cfg)] if cfg.exists() else []) + [str(df)]
        p = run(cmd)
        if p.returncode == 0:
            R.ok("dockerfile: hadolint", run([hadolint, "--version"]).stdout.strip())
        else:
            R.fail("dockerfile: hadolint", p.stdout + p.stderr)
    else:
        R.fail("dockerfile: hadolint", "hadolint not found (scripts/install-deploy-tools.sh installs it)")


# ---------------------------------------------------------------------------------------------
# Kubernetes
# ---------------------------------------------------------------------------------------------
def load_crd_schemas() -> dict[tuple[str, str], dict]:
    out = {}
    for p in sorted((K8S / "schemas").glob("*.json")):
        s = json.loads(p.read_text())
        out[(s["x-api-version"], s["x-kind"])] = s
    return out


def validate_objects(overlay: str, objs: list[dict], versions: list[str], crds: dict) -> None:
    import jsonschema
    import kubernetes_validate

    problems, crd_used = [], set()
    for obj in objs:
        ident = f"{obj.get('kind')}/{obj.get('metadata', {}).get('name')}"
        key = (obj.get("apiVersion"), obj.get("kind"))
        if key in crds:
            crd_used.add(obj["kind"])
            v = jsonschema.Draft202012Validator(crds[key])
            for err in sorted(v.iter_errors(obj), key=lambda e: list(e.path)):
                problems.append(f"{ident}: {'/'.join(map(str, err.path))}: {err.message}")
            continue
        for ver in versions:
            try:
                kubernetes_validate.validate(obj, ver, strict=True)
            except kubernetes_validate.ValidationError as e:
                problems.append(f"{ident} (k8s {ver}): {'/'.join(map(str, e.path))}: {e.message}")
            except kubernetes_validate.SchemaNotFoundError as e:
                problems.append(f"{ident}: {e.message}; add a schema to deploy/k8s/schemas")
    detail = f"{len(objs)} objects, Kubernetes {', '.join(versions)} strict"
    if crd_used:
        detail += f"; {', '.join(sorted(crd_used))} against deploy/k8s/schemas"
    R.check(f"k8s[{overlay}]: objects validate against the schemas", problems, detail)


def labels_match(selector: dict, labels: dict) -> bool:
    ml = selector.get("matchLabels", selector if "matchExpressions" not in selector else {})
    if not all(labels.get(k) == v for k, v in ml.items()):
        return False
    for ex in selector.get("matchExpressions", []):
        val, op = labels.get(ex["key"]), ex["operator"]
        if op == "In" and val not in ex.get("values", []):
            return False
        if op == "NotIn" and val in ex.get("values", []):
            return False
        if op == "Exists" and ex["key"] not in labels:
            return False
        if op == "DoesNotExist" and ex["key"] in labels:
            return False
    return True


def port_of(addr: str) -> int:
    return int(str(addr).rsplit(":", 1)[-1])


def limit_problems(cfg: dict, where: str) -> list[str]:
    """max_queue / max_batch_factors must be integers >= 1, or the server refuses to start."""
    problems = []
    for key in LIMIT_KEYS:
        v = cfg.get(key)
        if v is None:
            continue
        if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, str) and v.isdigit())):
            problems.append(f"{where}: {key} = {v!r} is not an integer")
        elif int(v) < 1:
            problems.append(f"{where}: {key} = {v} (the server refuses values below 1)")
    return problems


def promql_numbers(expr: str) -> list[str]:
    """Numeric literals of an expression, outside strings, label matchers and range selectors."""
    e = re.sub(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'|`[^`]*`', " ", expr)
    e = re.sub(r"\{[^}]*\}|\[[^\]]*\]", " ", e)
    e = re.sub(r"\boffset\s+\S+", " ", e)
    return re.findall(r"(?<![\w:.])(?:0x[0-9a-fA-F]+|\d+(?:\.\d*)?(?:[eE][+-]?\d+)?|\.\d+)(?![\w:.])", e)


def check_overlay_semantics(overlay: str, objs: list[dict], adapter_names: set[str],
                            rule_groups: list[dict], promtool: str | None) -> None:
    by_kind: dict[str, list[dict]] = {}
    for o in objs:
        by_kind.setdefault(o["kind"], []).append(o)
    name = lambda o: o["metadata"]["name"]  # noqa: E731
    problems: list[str] = []

    deps = [d for d in by_kind.get("Deployment", []) if name(d) == "cvp-server"]
    if len(deps) != 1:
        R.fail(f"k8s[{overlay}]: one Deployment cvp-server", f"found {len(deps)}")
        return
    dep = deps[0]
    pod = dep["spec"]["template"]
    pod_labels = pod["metadata"].get("labels", {})
    spec = pod["spec"]
    ctrs = [c for c in spec["containers"] if c["name"] == "cvp-server"]
    if len(ctrs) != 1:
        R.fail(f"k8s[{overlay}]: container cvp-server", "missing")
        return
    c = ctrs[0]
    if not labels_match(dep["spec"]["selector"], pod_labels):
        problems.append("Deployment selector does not match its pod template labels")

    # --- config: ConfigMap mounted at /etc/cvp, passed with --config, keys known --------------
    cfg, cfg_problems = None, []
    args = c.get("args", []) + c.get("command", [])
    if "--config" not in args or args[args.index("--config") + 1] != "/etc/cvp/server.toml":
        cfg_problems.append("container args do not pass --config /etc/cvp/server.toml")
    mounts = {m["mountPath"]: m for m in c.get("volumeMounts", [])}
    vols = {v["name"]: v for v in spec.get("volumes", [])}
    m = mounts.get("/etc/cvp")
    cm_name = m and vols.get(m["name"], {}).get("configMap", {}).get("name")
    cms = {name(o): o for o in by_kind.get("ConfigMap", [])}
    if not cm_name:
        cfg_problems.append("no ConfigMap volume mounted at /etc/cvp")
    elif cm_name not in cms:
        cfg_problems.append(f"ConfigMap {cm_name} mounted at /etc/cvp is not in the rendered output")
    elif "server.toml" not in cms[cm_name].get("data", {}):
        cfg_problems.append(f"ConfigMap {cm_name} has no server.toml")
    else:
        try:
            cfg = tomllib.loads(cms[cm_name]["data"]["server.toml"])
            cfg_problems += [f"server.toml: unknown key {k}" for k in sorted(set(cfg) - SERVER_TOML_KEYS)]
            cfg_problems += [f"server.toml: missing key {k}" for k in sorted(REQUIRED_TOML_KEYS - set(cfg))]
        except tomllib.TOMLDecodeError as e:
            cfg_problems.append(f"server.toml does not parse: {e}")
    R.check(f"k8s[{overlay}]: ConfigMap server.toml mounted at /etc/cvp and passed with --config",
            cfg_problems)
    if cfg is None or cfg_problems:
        return
    eff = dict(cfg)
    for e in c.get("env", []):
        if e["name"] in ENV_TO_KEY and "value" in e:
            eff[ENV_TO_KEY[e["name"]]] = e["value"]
        elif e["name"].startswith("CVP_") and e["name"] not in ENV_TO_KEY and e["name"] != "CVP_CONFIG":
            problems.append(f"env {e['name']} is not a documented CVP_* variable")
    grpc_port, metrics_port = port_of(eff["listen"]), port_of(eff["metrics_listen"])
    drain = int(eff["drain_grace_seconds"])

    # --- ports and probes --------------------------------------------------------------------
    cports = {p.get("name"): p["containerPort"] for p in c.get("ports", [])}
    if cports.get("grpc") != grpc_port:
        problems.append(f"container port grpc={cports.get('grpc')} but listen port is {grpc_port}")
    if cports.get("metrics") != metrics_port:
        problems.append(f"container port metrics={cports.get('metrics')} but metrics_listen port is {metrics_port}")
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        pr = c.get(probe)
        if not pr:
            problems.append(f"no {probe}")
        elif "grpc" not in pr:
            problems.append(f"{probe} is not a gRPC probe")
        elif pr["grpc"].get("port") != grpc_port:
            problems.append(f"{probe} checks port {pr['grpc'].get('port')}, server listens on {grpc_port}")
        elif pr["grpc"].get("service", "") not in ("", "cvp.planner.v1.Planner"):
            problems.append(f"{probe} asks for health service {pr['grpc']['service']!r}")
    pre = c.get("lifecycle", {}).get("preStop", {})
    sleep = None
    if "sleep" in pre:
        sleep = int(pre["sleep"]["seconds"])
    elif "exec" in pre:
        cmd = pre["exec"].get("command", [])
        if len(cmd) == 2 and cmd[0].endswith("sleep") and cmd[1].isdigit():
            sleep = int(cmd[1])
    if sleep is None:
        problems.append("no preStop sleep")
    tgps = spec.get("terminationGracePeriodSeconds", 30)
    if sleep is not None and tgps <= sleep + drain:
        problems.append(f"terminationGracePeriodSeconds {tgps} <= preStop {sleep} s + drain grace {drain} s")
    lv = c.get("livenessProbe", {})
    if lv and lv.get("periodSeconds", 10) * lv.get("failureThreshold", 3) <= (sleep or 0) + drain:
        problems.append("liveness probe would restart a draining replica (period*failureThreshold <= preStop + drain)")
    R.check(f"k8s[{overlay}]: gRPC probes, ports, preStop and terminationGracePeriodSeconds",
            problems, f"grace {tgps} s > preStop {sleep} s + drain {drain} s")

    # --- security, resources, device ---------------------------------------------------------
    problems = []
    psc, csc = spec.get("securityContext", {}), c.get("securityContext", {})
    if not (psc.get("runAsNonRoot") or csc.get("runAsNonRoot")):
        problems.append("runAsNonRoot is not set")
    if (csc.get("runAsUser", psc.get("runAsUser")) or 0) == 0:
        problems.append("runAsUser is 0 or unset")
    if csc.get("allowPrivilegeEscalation") is not False:
        problems.append("allowPrivilegeEscalation is not false")
    res = c.get("resources", {})
    if not res.get("requests", {}).get("cpu") or not res.get("requests", {}).get("memory"):
        problems.append("no cpu/memory requests")
    if not res.get("limits", {}).get("memory"):
        problems.append("no memory limit")
    gpu = res.get("limits", {}).get("nvidia.com/gpu")
    dev = str(eff["device"])
    if dev.startswith("cuda"):
        if not gpu or int(gpu) < 1:
            problems.append(f"device {dev} but no nvidia.com/gpu limit")
        if not any(t.get("key") == "nvidia.com/gpu" for t in spec.get("tolerations", [])):
            problems.append(f"device {dev} but no toleration for nvidia.com/gpu")
        if not spec.get("nodeSelector") and not spec.get("affinity", {}).get("nodeAffinity"):
            problems.append(f"device {dev} but no node selector / node affinity for GPU nodes")
    elif dev == "cpu":
        if gpu:
            problems.append("device cpu but the pod requests nvidia.com/gpu")
    else:
        problems.append(f"device {dev!r} is neither cpu nor cuda:N")
    for mp, mnt in mounts.items():
        v = vols.get(mnt["name"])
        if v is None:
            problems.append(f"volumeMount {mp} has no volume {mnt['name']}")
        elif "persistentVolumeClaim" in v:
            claim = v["persistentVolumeClaim"]["claimName"]
            if claim not in {name(o) for o in by_kind.get("PersistentVolumeClaim", [])}:
                problems.append(f"volume {mnt['name']} uses PVC {claim}, which is not rendered")
    bundle = str(eff["bundle"])
    if not bundle.startswith("/opt/cvp/bundles/") and not any(bundle.startswith(mp.rstrip("/") + "/") for mp in mounts):
        problems.append(f"bundle {bundle} is neither baked in the image (/opt/cvp/bundles) nor on a mounted volume")
    R.check(f"k8s[{overlay}]: security context, resources, device {dev}, bundle {bundle}", problems)

    # --- Services, PDB ----------------------------------------------------------------------
    problems = []
    svcs = by_kind.get("Service", [])
    headless = [s for s in svcs if s["spec"].get("clusterIP") == "None"]
    normal = [s for s in svcs if s["spec"].get("clusterIP") != "None"]
    if not headless:
        problems.append("no headless Service (clusterIP: None) for client-side balancing")
    if not normal:
        problems.append("no ClusterIP Service")
    for s in svcs:
        if not labels_match(s["spec"].get("selector", {}), pod_labels):
            problems.append(f"Service {name(s)} selector does not match the pods")
        for p in s["spec"].get("ports", []):
            tp = p.get("targetPort", p["port"])
            if (isinstance(tp, str) and tp not in cports) or (isinstance(tp, int) and tp not in cports.values()):
                problems.append(f"Service {name(s)} port {p.get('name')} targets {tp}, not a container port")
        if s in headless and s["spec"].get("publishNotReadyAddresses"):
            problems.append(f"headless Service {name(s)} publishes not-ready (draining) pods")
    pdbs = by_kind.get("PodDisruptionBudget", [])
    if not pdbs:
        problems.append("no PodDisruptionBudget")
    for p in pdbs:
        if not labels_match(p["spec"]["selector"], pod_labels):
            problems.append(f"PodDisruptionBudget {name(p)} selector does not match the pods")
    R.check(f"k8s[{overlay}]: headless + ClusterIP Services and PDB select the pods", problems,
            f"{len(svcs)} Services, {len(pdbs)} PDB")

    # --- limits: the fill rules divide by what the server exports, so any valid value works --
    R.check(f"k8s[{overlay}]: max_queue / max_batch_factors are integers >= 1",
            limit_problems(eff, "server.toml (with the container's CVP_* env)"),
            ", ".join(f"{k}={eff[k]}" for k in LIMIT_KEYS))

    # --- HPA ---------------------------------------------------------------------------------
    for hpa in by_kind.get("HorizontalPodAutoscaler", []):
        problems = []
        ref = hpa["spec"]["scaleTargetRef"]
        if (ref.get("kind"), ref.get("name")) != ("Deployment", name(dep)):
            problems.append(f"scaleTargetRef {ref} is not Deployment/{name(dep)}")
        if "replicas" in dep["spec"]:
            problems.append("Deployment sets spec.replicas although an HPA scales it")
        for met in hpa["spec"].get("metrics", []):
            if met["type"] == "Pods":
                mn = met["pods"]["metric"]["name"]
                if mn not in adapter_names:
                    problems.append(f"HPA metric {mn} is not exposed by deploy/k8s/prometheus-adapter/rules.yaml")
                if mn not in documented_metrics() and mn not in adapter_names:
                    problems.append(f"HPA metric {mn} is not documented")
        R.check(f"k8s[{overlay}]: HPA scales the Deployment on an adapter-exposed metric", problems)

    # --- ServiceMonitor / PodMonitor -------------------------------------------------------
    for sm in by_kind.get("ServiceMonitor", []):
        problems = []
        sel = [s for s in svcs if labels_match(sm["spec"]["selector"], s["metadata"].get("labels", {}))]
        if not sel:
            problems.append("selects no Service")
        for s in sel:
            pnames = {p.get("name") for p in s["spec"].get("ports", [])}
            for ep in sm["spec"]["endpoints"]:
                if ep.get("port") not in pnames:
                    problems.append(f"endpoint port {ep.get('port')} is not a port of Service {name(s)}")
            jl = sm["spec"].get("jobLabel")
            job = s["metadata"].get("labels", {}).get(jl) if jl else name(s)
            if job != JOB:
                problems.append(f"job label would be {job!r}, the alert rules expect {JOB!r}")
        R.check(f"k8s[{overlay}]: ServiceMonitor scrapes the metrics port with job={JOB}", problems,
                ", ".join(name(s) for s in sel))
    for pr in by_kind.get("PrometheusRule", []):
        problems = []
        if pr["spec"]["groups"] != rule_groups:
            problems.append("spec.groups differ from deploy/prometheus/rules/*.yml "
                            "(regenerate: scripts/check-deploy.sh --update-prometheusrule)")
        if promtool:
            with tempfile.NamedTemporaryFile("w", suffix=".yml", delete=False) as f:
                yaml.safe_dump({"groups": pr["spec"]["groups"]}, f)
            p = run([promtool, "check", "rules", f.name])
            os.unlink(f.name)
            if p.returncode != 0:
                problems.append(p.stdout + p.stderr)
        R.check(f"k8s[{overlay}]: PrometheusRule equals deploy/prometheus/rules and passes promtool", problems)


def render_overlays(kubectl: list[str], out_dir: Path) -> dict[str, list[dict]]:
    rendered = {}
    overlays = sorted(p.parent for p in (K8S / "overlays").glob("*/kustomization.yaml"))
    if not overlays:
        R.fail("k8s: overlays", "no deploy/k8s/overlays/*/kustomization.yaml")
    for ov in overlays:
        p = run(kubectl + [str(ov)])
        if p.returncode != 0:
            R.fail(f"k8s[{ov.name}]: renders", p.stderr or p.stdout)
            continue
        (out_dir / f"{ov.name}.yaml").write_text(p.stdout)
        objs = [o for o in yaml.safe_load_all(p.stdout) if o]
        R.ok(f"k8s[{ov.name}]: renders", f"{len(objs)} objects -> {rel(out_dir / (ov.name + '.yaml'))}")
        rendered[ov.name] = objs
    return rendered


def adapter_rules() -> tuple[set[str], list[str]]:
    """Names the adapter exposes and their queries; checks rules.yaml == values.yaml rules."""
    problems, names, exprs = [], set(), []
    ad = K8S / "prometheus-adapter"
    try:
        rules = yaml.safe_load((ad / "rules.yaml").read_text())["rules"]
        values = yaml.safe_load((ad / "values.yaml").read_text())
        if values.get("rules", {}).get("custom") != rules:
            problems.append("values.yaml rules.custom differs from rules.yaml rules")
        for r in rules:
            for k in ("seriesQuery", "metricsQuery", "name", "resources"):
                if k not in r:
                    problems.append(f"adapter rule without {k}: {r}")
            ov = r.get("resources", {}).get("overrides", {})
            if ov.get("namespace", {}).get("resource") != "namespace" or ov.get("pod", {}).get("resource") != "pod":
                problems.append(f"adapter rule does not map namespace/pod labels to resources: {r.get('seriesQuery')}")
            series = promql_metric_names(r.get("seriesQuery", ""))
            exprs += [r.get("seriesQuery", ""), r.get("metricsQuery", "")]
            nm = r.get("name", {})
            if "as" in nm and "matches" in nm:
                for s in series:
                    names.add(re.sub(nm["matches"], nm["as"], s) if re.search(nm["matches"], s) else s)
            else:
                names |= series
    except (OSError, KeyError, TypeError, yaml.YAMLError) as e:
        problems.append(f"prometheus-adapter: {e}")
    R.check("k8s: prometheus-adapter rules.yaml and values.yaml agree and map pods", problems,
            "exposes " + ", ".join(sorted(names)))
    return names, exprs


# ---------------------------------------------------------------------------------------------
# Prometheus
# ---------------------------------------------------------------------------------------------
def rule_files() -> list[Path]:
    return sorted((PROM / "rules").glob("*.yml"))


def load_rule_groups() -> list[dict]:
    groups = []
    for f in rule_files():
        groups += yaml.safe_load(f.read_text()).get("groups", [])
    return groups


def promtool_has_kubernetes_sd(promtool: str) -> bool:
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "p.yml"
        cfg.write_text("scrape_configs:\n  - job_name: x\n    kubernetes_sd_configs:\n      - role: pod\n")
        return run([promtool, "check", "config", str(cfg)]).returncode == 0


def check_prometheus(promtool: str | None, documented: dict[str, str]) -> list[dict]:
    groups = load_rule_groups()
    recorded = {r["record"] for g in groups for r in g["rules"] if "record" in r}
    if not promtool:
        R.fail("prometheus: promtool", "promtool not found (scripts/install-deploy-tools.sh installs it)")
    else:
        p = run([promtool, "check", "rules"] + [str(f) for f in rule_files()])
        R.check("prometheus: promtool check rules", [] if p.returncode == 0 else [p.stdout + p.stderr],
                f"{sum(len(g['rules']) for g in groups)} rules in {len(rule_files())} files")
        cfg = PROM / "prometheus.yml"
        if promtool_has_kubernetes_sd(promtool):
            p = run([promtool, "check", "config", str(cfg)])
            R.check("prometheus: promtool check config", [] if p.returncode == 0 else [p.stdout + p.stderr])
        else:
            # Debian's prometheus is built without Kubernetes service discovery: check the file
            # with each kubernetes_sd_configs block swapped for a static one (same job, same
            # relabelling), and the kubernetes_sd blocks by shape.
            doc = yaml.safe_load(cfg.read_text())
            problems = []
            for sc in doc.get("scrape_configs", []):
                for sd in sc.pop("kubernetes_sd_configs", []) or []:
                    if sd.get("role") not in ("pod", "endpoints", "endpointslice", "service", "node", "ingress"):
                        problems.append(f"job {sc['job_name']}: kubernetes_sd role {sd.get('role')!r}")
                    extra = set(sd) - {"role", "namespaces", "selectors", "api_server", "kubeconfig_file",
                                       "attach_metadata", "tls_config", "authorization", "follow_redirects"}
                    if extra:
                        problems.append(f"job {sc['job_name']}: unknown kubernetes_sd keys {sorted(extra)}")
                    sc.setdefault("static_configs", []).append({"targets": ["127.0.0.1:9400"]})
            with tempfile.TemporaryDirectory() as d:
                tmp = Path(d) / "prometheus.yml"
                tmp.write_text(yaml.safe_dump(doc))
                os.symlink(PROM / "rules", Path(d) / "rules")
                p = run([promtool, "check", "config", str(tmp)])
                if p.returncode != 0:
                    problems.append(p.stdout + p.stderr)
            R.check("prometheus: promtool check config", problems,
                    "this promtool has no Kubernetes SD (Debian build): kubernetes_sd_configs checked by shape")
        tests = sorted((PROM / "tests").glob("*.yml"))
        if tests:
            p = run([promtool, "test", "rules"] + [str(t) for t in tests], cwd=PROM / "tests")
            R.check("prometheus: promtool test rules", [] if p.returncode == 0 else [p.stdout + p.stderr],
                    f"{len(tests)} test files")
        else:
            R.fail("prometheus: promtool test rules", "no deploy/prometheus/tests/*.yml")

    exprs = [r["expr"] for g in groups for r in g["rules"]]
    problems = check_metric_names("rules", exprs, documented, recorded)
    problems += [f"recording rule {n} does not follow level:metric:operations" for n in recorded
                 if n.count(":") != 2]
    R.check("prometheus: rules use only documented metrics and defined recordings", problems)

    # The fills divide by the limits each replica exports; a constant divisor would have to be
    # kept equal to every server.toml by hand (and is wrong while replicas differ).
    problems = []
    records = {r["record"]: r["expr"] for g in groups for r in g["rules"] if "record" in r}
    for gauge in sorted(set(FILL_RULES.values())):
        if documented.get(gauge) != "gauge":
            problems.append(f"{gauge} is not a gauge in docs/operations.md's metric table")
    for rec, gauge in FILL_RULES.items():
        if rec not in records:
            problems.append(f"no recording rule {rec}")
            continue
        expr = records[rec]
        if gauge not in promql_metric_names(expr):
            problems.append(f"{rec} does not divide by {gauge}: {expr}")
        nums = promql_numbers(expr)
        if nums:
            problems.append(f"{rec} has hard-coded numbers {nums} (divide by {gauge} instead): {expr}")
    R.check("prometheus: fill rules divide by cvp_max_queue / cvp_max_batch_factors, no constant divisor",
            problems, ", ".join(f"{k} / {v}" for k, v in FILL_RULES.items()))

    problems = []
    alerts = {r["alert"]: r for g in groups for r in g["rules"] if "alert" in r}
    for want in ("CvpReplicaDown", "CvpLatencyP95High", "CvpErrorRatioHigh", "CvpQueueSaturated",
                 "CvpNotBatchInvariant"):
        if want not in alerts:
            problems.append(f"no alert {want}")
    for a in alerts.values():
        if "severity" not in a.get("labels", {}):
            problems.append(f"alert {a['alert']} has no severity label")
        if not a.get("annotations", {}).get("summary"):
            problems.append(f"alert {a['alert']} has no summary")
    jobs = {sc["job_name"] for sc in yaml.safe_load((PROM / "prometheus.yml").read_text())["scrape_configs"]}
    if JOB not in jobs:
        problems.append(f"prometheus.yml has no job {JOB}")
    R.check("prometheus: required alerts, severities, job names", problems, f"{len(alerts)} alerts")
    return groups


# ---------------------------------------------------------------------------------------------
# Grafana
# ---------------------------------------------------------------------------------------------
def check_grafana(documented: dict[str, str], recorded: set[str]) -> None:
    files = sorted((DEPLOY / "grafana").glob("*.json"))
    if not files:
        R.fail("grafana: dashboards", "no deploy/grafana/*.json")
    for f in files:
        try:
            dash = json.loads(f.read_text())
        except json.JSONDecodeError as e:
            R.fail(f"grafana[{f.name}]: JSON parses", str(e))
            continue
        R.ok(f"grafana[{f.name}]: JSON parses")
        problems, exprs, ids = [], [], []

        def walk(panels):
            for p in panels:
                ids.append(p.get("id"))
                if p.get("type") != "row":
                    if not p.get("targets"):
                        problems.append(f"panel {p.get('title')!r} has no targets")
                    if "gridPos" not in p:
                        problems.append(f"panel {p.get('title')!r} has no gridPos")
                for t in p.get("targets", []):
                    if t.get("expr"):
                        exprs.append(t["expr"])
                walk(p.get("panels", []))
        walk(dash.get("panels", []))
        for v in dash.get("templating", {}).get("list", []):
            q = v.get("query")
            if isinstance(q, dict):
                q = q.get("query")
            if v.get("type") == "query" and q:
                exprs.append(q)
        if len(ids) != len(set(ids)):
            problems.append("panel ids are not unique")
        if not dash.get("uid") or not dash.get("title"):
            problems.append("dashboard needs uid and title")
        problems += check_metric_names(f.name, exprs, documented, recorded)
        used = set()
        for e in exprs:
            used |= {re.sub(r"_(bucket|sum|count|total)$", "", n) for n in promql_metric_names(e)}
        want = ["cvp_requests", "cvp_request_duration_seconds", "cvp_queue_depth", "cvp_batch_factors",
                "cvp_step_duration_seconds", "cvp_device_memory_used_bytes", "cvp_bundle_info"]
        problems += [f"dashboard shows nothing of {w}" for w in want if w not in used]
        R.check(f"grafana[{f.name}]: panels, documented metric names only, fleet coverage", problems,
                f"{len(ids)} panels, {len(exprs)} queries")


# ---------------------------------------------------------------------------------------------
def update_prometheusrule() -> None:
    groups = load_rule_groups()
    obj = {"apiVersion": "monitoring.coreos.com/v1", "kind": "PrometheusRule",
           "metadata": {"name": "cvp-server", "labels": {"app.kubernetes.io/name": "cvp-server"}},
           "spec": {"groups": groups}}
    path = K8S / "components/monitoring/prometheusrule.yaml"
    header = ("# GENERATED from deploy/prometheus/rules/*.yml by scripts/check-deploy.sh "
              "--update-prometheusrule; do not edit.\n")
    path.write_text(header + yaml.safe_dump(obj, sort_keys=False, width=120))
    print(f"wrote {rel(path)}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kubectl", default=os.environ.get("KUBECTL", "kubectl"))
    ap.add_argument("--kustomize", default=os.environ.get("KUSTOMIZE", ""))
    ap.add_argument("--promtool", default=os.environ.get("PROMTOOL", "promtool"))
    ap.add_argument("--hadolint", default=os.environ.get("HADOLINT", "hadolint"))
    ap.add_argument("--site-packages", default=os.environ.get("CVP_SITE_PACKAGES", ""))
    ap.add_argument("--k8s-versions", default=os.environ.get("K8S_VERSIONS", "1.30.0,1.37.0"))
    ap.add_argument("--out", default=os.environ.get("CHECK_DEPLOY_OUT", ""))
    ap.add_argument("--update-prometheusrule", action="store_true")
    a = ap.parse_args()
    if a.update_prometheusrule:
        update_prometheusrule()
        return 0

    documented = documented_metrics()
    if documented:
        R.ok("docs: metric names from docs/operations.md", f"{len(documented)} metrics")
    else:
        R.fail("docs: metric names from docs/operations.md", "no metric table found")

    site = Path(a.site_packages) if a.site_packages else None
    check_dockerfile(shutil.which(a.hadolint), site)

    promtool = shutil.which(a.promtool)
    groups = check_prometheus(promtool, documented)
    recorded = {r["record"] for g in groups for r in g["rules"] if "record" in r}
    check_grafana(documented, recorded)

    adapter_names, adapter_exprs = adapter_rules()
    R.check("k8s: prometheus-adapter queries use documented metrics",
            check_metric_names("prometheus-adapter", adapter_exprs, documented, recorded))

    if a.kustomize and shutil.which(a.kustomize):
        render = [shutil.which(a.kustomize), "build"]
    elif shutil.which(a.kubectl):
        render = [shutil.which(a.kubectl), "kustomize"]
    else:
        R.fail("k8s: kubectl / kustomize", "neither found (scripts/install-deploy-tools.sh installs kubectl)")
        render = None
    if render:
        out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="cvp-k8s-"))
        out.mkdir(parents=True, exist_ok=True)
        try:
            import kubernetes_validate  # noqa: F401
            have_kv = True
        except ImportError:
            have_kv = False
            R.fail("k8s: kubernetes-validate", "not importable (scripts/install-deploy-tools.sh installs it)")
        crds = load_crd_schemas()
        versions = [v.strip() for v in a.k8s_versions.split(",") if v.strip()]
        for ov, objs in render_overlays(render, out).items():
            if have_kv:
                validate_objects(ov, objs, versions, crds)
            check_overlay_semantics(ov, objs, adapter_names, groups, promtool)

    line = f"check-deploy: {R.passed} passed, {R.failed} failed"
    if R.skipped:
        line += f", {R.skipped} skipped"
    print(line)
    return 1 if R.failed else 0


if __name__ == "__main__":
    sys.exit(main())
