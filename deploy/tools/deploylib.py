"""Shared helpers of the deployment checks (deploy/tests, run through scripts/check-deploy.sh).

The files are read with the parsers their own tools use, not with regexes:
  Dockerfile   `dockerfile` (PyPI): BuildKit's own Dockerfile parser (Go, moby/buildkit), so
               continuation lines, JSON and shell forms, flags (--from, --mount, --chown),
               ENV key=value pairs and heredocs come out as Docker reads them.
  PromQL       `promql-parser` (PyPI): a PromQL parser (Rust, GreptimeTeam) returning an AST;
               metric names are its VectorSelector names, numbers its NumberLiteral values.
  Server keys  deploy/tools/server-options.json, which a Rust test in cvp-server keeps equal to
               the real ServerArgs type (TOML keys and CVP_* environment variables).
  YAML, JSON, TOML: PyYAML, json, tomllib.
"""
from __future__ import annotations

import fnmatch
import functools
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
PROM = DEPLOY / "prometheus"
GRAFANA = DEPLOY / "grafana"
DOCKERFILE = ROOT / "Dockerfile"
SERVER_OPTIONS = DEPLOY / "tools/server-options.json"

# server.toml: keys every deployment sets explicitly ...
REQUIRED_TOML_KEYS = {"listen", "metrics_listen", "bundle", "device", "drain_grace_seconds",
                      "max_queue", "max_batch_factors"}
# ... of which these are limits the server refuses below 1 (server/src/config.rs) and exports as
# gauges, which the fill recording rules divide by.
LIMIT_KEYS = {"max_queue": "cvp_max_queue", "max_batch_factors": "cvp_max_batch_factors"}
FILL_RULES = {"instance:cvp_queue_fill:ratio": "cvp_max_queue",
              "instance:cvp_batch_fill:ratio_rate5m": "cvp_max_batch_factors",
              "job:cvp_batch_fill:ratio_rate5m": "cvp_max_batch_factors"}
REQUIRED_ALERTS = ("CvpReplicaDown", "CvpLatencyP95High", "CvpErrorRatioHigh", "CvpQueueSaturated",
                   "CvpNotBatchInvariant", "CvpSafetyRejectionsHigh", "CvpSafetyNonFiniteActions")
# What the fleet dashboard must show something of (suffixes _bucket/_sum/_count/_total dropped).
DASHBOARD_COVERS = ("cvp_requests", "cvp_request_duration_seconds", "cvp_queue_depth",
                    "cvp_batch_factors", "cvp_step_duration_seconds", "cvp_device_memory_used_bytes",
                    "cvp_bundle_info", "cvp_safety_plans", "cvp_safety_violations")
CI_SCRIPTS = ("scripts/setup-venv.sh", "scripts/build.sh")
# Series Prometheus itself makes for every target.
PROMETHEUS_SYNTHETIC = {"up", "scrape_duration_seconds", "scrape_samples_scraped"}
JOB = "cvp-server"
HEALTH_SERVICES = ("", "cvp.planner.v1.Planner")


def rel(p: Path) -> str:
    try:
        return str(Path(p).relative_to(ROOT))
    except ValueError:
        return str(p)


def run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


# ---------------------------------------------------------------------------------------------
# Tools: $KUBECTL / $PROMTOOL / $HADOLINT / $KUSTOMIZE, looked up in this interpreter's venv bin
# first (where scripts/install-deploy-tools.sh puts kubectl and hadolint), then on PATH.
# ---------------------------------------------------------------------------------------------
def find_tool(env: str, default: str) -> str | None:
    name = os.environ.get(env, default)
    if not name:
        return None
    if os.sep in name:
        return name if os.access(name, os.X_OK) else None
    venv_bin = Path(sys.executable).parent
    return shutil.which(name, path=str(venv_bin)) or shutil.which(name)


def k8s_versions() -> list[str]:
    return [v.strip() for v in os.environ.get("K8S_VERSIONS", "1.30.0,1.37.0").split(",") if v.strip()]


def site_packages() -> Path | None:
    """The project venv's site-packages (CVP_SITE_PACKAGES, else .venv's), or None."""
    sp = os.environ.get("CVP_SITE_PACKAGES")
    if sp is None and (ROOT / ".venv/bin/python").exists():
        p = run([str(ROOT / ".venv/bin/python"), "-c",
                 "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
        sp = p.stdout.strip() if p.returncode == 0 else ""
    return Path(sp) if sp else None


# ---------------------------------------------------------------------------------------------
# Server options (server-options.json, kept equal to ServerArgs by a Rust test)
# ---------------------------------------------------------------------------------------------
@functools.cache
def server_options() -> tuple[frozenset[str], dict[str, str]]:
    """(TOML keys the server accepts, CVP_* variable -> key)."""
    doc = json.loads(SERVER_OPTIONS.read_text())
    return frozenset(doc["toml_keys"]), dict(doc["env"])


def config_key_problems(cfg: dict, where: str) -> list[str]:
    keys, _ = server_options()
    problems = [f"{where}: unknown key {k} (not in deploy/tools/server-options.json)"
                for k in sorted(set(cfg) - keys)]
    problems += [f"{where}: missing key {k}" for k in sorted(REQUIRED_TOML_KEYS - set(cfg))]
    return problems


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


def port_of(addr: str) -> int:
    return int(str(addr).rsplit(":", 1)[-1])


# ---------------------------------------------------------------------------------------------
# docs/operations.md: the metric table (| `cvp_x` | counter ... |)
# ---------------------------------------------------------------------------------------------
@functools.cache
def documented_metrics() -> dict[str, str]:
    text = (ROOT / "docs/operations.md").read_text()
    metrics = {}
    for m in re.finditer(r"^\|\s*`(cvp_[a-z0-9_]+)`\s*\|\s*([^|]+?)\s*\|", text, re.M):
        metrics[m.group(1)] = m.group(2).split()[0].lower()  # counter / histogram / gauge
    return metrics


# ---------------------------------------------------------------------------------------------
# PromQL (promql-parser's AST)
# ---------------------------------------------------------------------------------------------
def promql_ast(expr: str):
    """The AST of a PromQL expression; raises ValueError when it does not parse."""
    import promql_parser

    return promql_parser.parse(expr)


def promql_metric_names(expr: str) -> set[str]:
    """Metric names the expression selects: every vector selector's name (also inside range
    selectors and subqueries), or its __name__="..." matcher."""
    import promql_parser as pp

    names: set[str] = set()

    def visit(node):
        if isinstance(node, pp.VectorSelector):
            if node.name:
                names.add(node.name)
            else:
                names.update(m.value for m in node.matchers.matchers
                             if m.name == "__name__" and m.op == pp.MatchOp.Equal)

    pp.walk(promql_ast(expr), visit)
    return names


def promql_numbers(expr: str) -> list[float]:
    """The number literals of an expression (durations of ranges and offsets are not numbers)."""
    import promql_parser as pp

    nums: list[float] = []

    def visit(node):
        if isinstance(node, pp.NumberLiteral):
            nums.append(node.val)

    pp.walk(promql_ast(expr), visit)
    return nums


def strip_metric_suffix(name: str, suffixes=("_bucket", "_sum", "_count")) -> str:
    for s in suffixes:
        if name.endswith(s):
            return name[: -len(s)]
    return name


def metric_name_problems(where: str, exprs: list[str], recorded: set[str]) -> list[str]:
    """Every selected name is documented in docs/operations.md (histograms only with
    _bucket/_sum/_count), a recording rule, or a series Prometheus makes itself."""
    documented = documented_metrics()
    problems = []
    for expr in exprs:
        try:
            names = promql_metric_names(expr)
        except ValueError as e:
            problems.append(f"{where}: does not parse as PromQL ({e}): {expr}")
            continue
        for name in sorted(names):
            if name in PROMETHEUS_SYNTHETIC or name in recorded:
                continue
            if name in documented:
                if documented[name] == "histogram":
                    problems.append(f"{where}: histogram {name} used without _bucket/_sum/_count: {expr}")
                continue
            base = strip_metric_suffix(name)
            if base != name and documented.get(base) == "histogram":
                continue
            if ":" in name:
                problems.append(f"{where}: recording rule {name} is not defined in deploy/prometheus/rules")
            else:
                problems.append(f"{where}: metric {name} is not in docs/operations.md")
    return problems


# ---------------------------------------------------------------------------------------------
# Grafana: its template syntax turned into the PromQL Grafana sends
# ---------------------------------------------------------------------------------------------
GRAFANA_INTERVALS = {"__rate_interval": "5m", "__interval": "1m", "__range": "1h",
                     "__interval_ms": "60000", "__range_s": "3600", "__range_ms": "3600000"}


def grafana_interpolate(expr: str, variables: dict[str, str]) -> str:
    """Grafana replaces $var, ${var}, ${var:format} and [[var]] before sending the query; the
    built-in intervals become durations, dashboard variables a sample value."""
    def sub(m):
        name = m.group(1) or m.group(2) or m.group(3)
        return GRAFANA_INTERVALS.get(name, variables.get(name, "x"))
    return re.sub(r"\$\{(\w+)(?::[^}]*)?\}|\[\[(\w+)\]\]|\$(\w+)", sub, expr)


def grafana_query_exprs(query: str) -> list[str]:
    """The PromQL in a Grafana Prometheus variable query: label_values(selector, label),
    query_result(expr), or none for label_values(label) / label_names() / metrics(re)."""
    q = query.strip()
    if q.startswith("label_values(") and q.endswith(")"):
        inner = q[len("label_values("):-1]
        selector, comma, _label = inner.rpartition(",")
        return [selector.strip()] if comma else []
    if q.startswith("query_result(") and q.endswith(")"):
        return [q[len("query_result("):-1]]
    if q.startswith(("label_names(", "metrics(")):
        return []
    return [q]


# ---------------------------------------------------------------------------------------------
# prometheus-adapter: the queries it sends (<<.Series>> etc. filled as the adapter fills them)
# ---------------------------------------------------------------------------------------------
def adapter_metrics_query(template: str, series: str) -> str:
    q = (template.replace("<<.Series>>", series)
         .replace("<<.LabelMatchers>>", 'namespace="cvp",pod=~"cvp-server-a|cvp-server-b"')
         .replace("<<.GroupBy>>", "pod"))
    if "<<" in q:
        raise ValueError(f"unknown prometheus-adapter template field in {template!r}")
    return q


@dataclass
class AdapterRules:
    names: set[str] = field(default_factory=set)     # metric names the adapter exposes
    exprs: list[str] = field(default_factory=list)   # the PromQL it sends
    problems: list[str] = field(default_factory=list)


@functools.cache
def adapter_rules() -> AdapterRules:
    out = AdapterRules()
    ad = K8S / "prometheus-adapter"
    try:
        rules = yaml.safe_load((ad / "rules.yaml").read_text())["rules"]
        values = yaml.safe_load((ad / "values.yaml").read_text())
    except (OSError, KeyError, TypeError, yaml.YAMLError) as e:
        out.problems.append(f"prometheus-adapter: {e}")
        return out
    if values.get("rules", {}).get("custom") != rules:
        out.problems.append("values.yaml rules.custom differs from rules.yaml rules")
    for r in rules:
        for k in ("seriesQuery", "metricsQuery", "name", "resources"):
            if k not in r:
                out.problems.append(f"adapter rule without {k}: {r}")
        ov = r.get("resources", {}).get("overrides", {})
        if ov.get("namespace", {}).get("resource") != "namespace" or ov.get("pod", {}).get("resource") != "pod":
            out.problems.append(f"adapter rule does not map namespace/pod labels to resources: {r.get('seriesQuery')}")
        sq = r.get("seriesQuery", "")
        out.exprs.append(sq)
        try:
            series = promql_metric_names(sq)
        except ValueError as e:
            out.problems.append(f"seriesQuery does not parse as PromQL ({e}): {sq}")
            continue
        for s in sorted(series):
            try:
                q = adapter_metrics_query(r.get("metricsQuery", ""), s)
                out.exprs.append(q)
                promql_ast(q)
            except ValueError as e:
                out.problems.append(f"metricsQuery for {s}: {e}")
        nm = r.get("name", {})
        for s in series:
            if "as" in nm and "matches" in nm and re.search(nm["matches"], s):
                out.names.add(re.sub(nm["matches"], nm["as"], s))
            else:
                out.names.add(s)
    return out


# ---------------------------------------------------------------------------------------------
# Prometheus rules
# ---------------------------------------------------------------------------------------------
def rule_files() -> list[Path]:
    return sorted((PROM / "rules").glob("*.yml"))


def load_rule_groups() -> list[dict]:
    groups = []
    for f in rule_files():
        groups += yaml.safe_load(f.read_text()).get("groups", [])
    return groups


def recorded_names(groups: list[dict]) -> set[str]:
    return {r["record"] for g in groups for r in g["rules"] if "record" in r}


def promtool_has_kubernetes_sd(promtool: str) -> bool:
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "p.yml"
        cfg.write_text("scrape_configs:\n  - job_name: x\n    kubernetes_sd_configs:\n      - role: pod\n")
        return run([promtool, "check", "config", str(cfg)]).returncode == 0


PROMETHEUSRULE = K8S / "components/monitoring/prometheusrule.yaml"


def prometheusrule_text() -> str:
    obj = {"apiVersion": "monitoring.coreos.com/v1", "kind": "PrometheusRule",
           "metadata": {"name": "cvp-server", "labels": {"app.kubernetes.io/name": "cvp-server"}},
           "spec": {"groups": load_rule_groups()}}
    header = ("# GENERATED from deploy/prometheus/rules/*.yml by scripts/check-deploy.sh "
              "--update-prometheusrule; do not edit.\n")
    return header + yaml.safe_dump(obj, sort_keys=False, width=120)


# ---------------------------------------------------------------------------------------------
# Dockerfile (BuildKit's parser)
# ---------------------------------------------------------------------------------------------
@dataclass
class Stage:
    name: str          # lower case, "" when unnamed
    image: str
    line: int
    cmds: list         # dockerfile.Command of the stage, FROM excluded

    def of(self, *instructions: str) -> list:
        want = {i.upper() for i in instructions}
        return [c for c in self.cmds if c.cmd.upper() in want]


def parse_dockerfile(path: Path = DOCKERFILE) -> list:
    import dockerfile

    return list(dockerfile.parse_file(str(path)))


def dockerfile_stages(path: Path = DOCKERFILE) -> list[Stage]:
    stages: list[Stage] = []
    for c in parse_dockerfile(path):
        if c.cmd.upper() == "FROM":
            v = list(c.value)
            name = v[2].lower() if len(v) >= 3 and v[1].upper() == "AS" else ""
            stages.append(Stage(name=name, image=v[0], line=c.start_line, cmds=[]))
        elif stages:
            stages[-1].cmds.append(c)
    return stages


def flags(cmd) -> dict[str, str]:
    """--from=builder --chown=a:b -> {"from": "builder", "chown": "a:b"} (repeated: the last)."""
    out = {}
    for f in cmd.flags:
        k, _, v = f.lstrip("-").partition("=")
        out[k] = v
    return out


def shell_words(cmd) -> list[str]:
    """The words of a RUN / CMD / ENTRYPOINT / HEALTHCHECK CMD: the exec form's argv, or the
    shell form tokenised as sh would split it (operators such as && as their own words); a
    `sh -c SCRIPT` argv includes SCRIPT's words."""
    value = list(cmd.value)
    if cmd.cmd.upper() == "HEALTHCHECK":
        if not value or value[0].upper() == "NONE":
            return []
        kind, value = value[0].upper(), value[1:]
        if kind == "CMD-SHELL":
            return _split_shell(" ".join(value))
    elif not cmd.json:
        return _split_shell(" ".join(value))
    words = list(value)
    if len(words) >= 3 and Path(words[0]).name in ("sh", "bash", "dash") and words[1] == "-c":
        words += _split_shell(words[2])
    return words


def _split_shell(script: str) -> list[str]:
    lex = shlex.shlex(script, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    return list(lex)


def runs(words: list[str], script: str, *args: str) -> bool:
    """Whether the words call SCRIPT (a repo path, also as ./path or /abs/.../path) followed by ARGS."""
    for i, w in enumerate(words):
        if w == script or w.endswith("/" + script):
            if list(words[i + 1:i + 1 + len(args)]) == list(args):
                return True
    return False


def env_pairs(cmd) -> dict[str, str]:
    v = list(cmd.value)
    return dict(zip(v[0::2], v[1::2]))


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
    """Repo scripts (scripts/, deploy/, .ci/) a shell script names, followed transitively."""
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


# ---------------------------------------------------------------------------------------------
# Kubernetes
# ---------------------------------------------------------------------------------------------
def overlay_names() -> list[str]:
    return sorted(p.parent.name for p in (K8S / "overlays").glob("*/kustomization.yaml"))


def render_command() -> list[str] | None:
    kustomize = find_tool("KUSTOMIZE", "")
    if kustomize:
        return [kustomize, "build"]
    kubectl = find_tool("KUBECTL", "kubectl")
    return [kubectl, "kustomize"] if kubectl else None


@dataclass
class Rendered:
    overlay: str
    ok: bool
    output: str                 # the YAML, or the error
    objs: list[dict]
    path: Path | None = None    # where the YAML was kept


@functools.cache
def render(overlay: str) -> Rendered:
    cmd = render_command()
    if cmd is None:
        return Rendered(overlay, False, "neither kustomize nor kubectl found", [])
    p = run(cmd + [str(K8S / "overlays" / overlay)])
    if p.returncode != 0:
        return Rendered(overlay, False, p.stderr or p.stdout, [])
    path = None
    out_dir = os.environ.get("CHECK_DEPLOY_OUT")
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        path = Path(out_dir) / f"{overlay}.yaml"
        path.write_text(p.stdout)
    return Rendered(overlay, True, p.stdout, [o for o in yaml.safe_load_all(p.stdout) if o], path)


def load_crd_schemas() -> dict[tuple[str, str], dict]:
    out = {}
    for p in sorted((K8S / "schemas").glob("*.json")):
        s = json.loads(p.read_text())
        out[(s["x-api-version"], s["x-kind"])] = s
    return out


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


def name(o: dict) -> str:
    return o["metadata"]["name"]


@dataclass
class Workload:
    """The cvp-server Deployment of a rendered overlay and what the checks derive from it."""
    objs: list[dict]
    by_kind: dict[str, list[dict]]
    dep: dict
    spec: dict                  # pod spec
    pod_labels: dict
    c: dict                     # the cvp-server container
    mounts: dict[str, dict]
    vols: dict[str, dict]
    cports: dict[str, int]
    cfg: dict | None            # the mounted server.toml
    config_problems: list[str]  # why cfg is unusable
    env_problems: list[str]     # CVP_* variables the server does not have
    eff: dict | None            # cfg with the container's CVP_* env applied (None: cfg unusable)


def workload(objs: list[dict]) -> Workload:
    """Raises ValueError when there is no single Deployment/container cvp-server."""
    by_kind: dict[str, list[dict]] = {}
    for o in objs:
        by_kind.setdefault(o["kind"], []).append(o)
    deps = [d for d in by_kind.get("Deployment", []) if name(d) == "cvp-server"]
    if len(deps) != 1:
        raise ValueError(f"expected one Deployment cvp-server, found {len(deps)}")
    dep = deps[0]
    pod = dep["spec"]["template"]
    spec = pod["spec"]
    ctrs = [c for c in spec["containers"] if c["name"] == "cvp-server"]
    if len(ctrs) != 1:
        raise ValueError("Deployment cvp-server has no container cvp-server")
    c = ctrs[0]
    mounts = {m["mountPath"]: m for m in c.get("volumeMounts", [])}
    vols = {v["name"]: v for v in spec.get("volumes", [])}
    w = Workload(objs=objs, by_kind=by_kind, dep=dep, spec=spec,
                 pod_labels=pod["metadata"].get("labels", {}), c=c, mounts=mounts, vols=vols,
                 cports={p.get("name"): p["containerPort"] for p in c.get("ports", [])},
                 cfg=None, config_problems=[], env_problems=[], eff=None)

    problems = w.config_problems
    args = c.get("args", []) + c.get("command", [])
    if "--config" not in args or args.index("--config") + 1 >= len(args) \
            or args[args.index("--config") + 1] != "/etc/cvp/server.toml":
        problems.append("container args do not pass --config /etc/cvp/server.toml")
    m = mounts.get("/etc/cvp")
    cm_name = m and vols.get(m["name"], {}).get("configMap", {}).get("name")
    cms = {name(o): o for o in by_kind.get("ConfigMap", [])}
    if not cm_name:
        problems.append("no ConfigMap volume mounted at /etc/cvp")
    elif cm_name not in cms:
        problems.append(f"ConfigMap {cm_name} mounted at /etc/cvp is not in the rendered output")
    elif "server.toml" not in cms[cm_name].get("data", {}):
        problems.append(f"ConfigMap {cm_name} has no server.toml")
    else:
        try:
            cfg = tomllib.loads(cms[cm_name]["data"]["server.toml"])
            problems += config_key_problems(cfg, f"ConfigMap {cm_name} server.toml")
            w.cfg = cfg
        except tomllib.TOMLDecodeError as e:
            problems.append(f"server.toml does not parse: {e}")
    _, env_to_key = server_options()
    eff = dict(w.cfg or {})
    for e in c.get("env", []):
        if e["name"] in env_to_key and "value" in e:
            eff[env_to_key[e["name"]]] = e["value"]
        elif e["name"].startswith("CVP_") and e["name"] not in env_to_key and e["name"] != "CVP_CONFIG":
            w.env_problems.append(f"env {e['name']} is not a CVP_* variable of the server "
                                  "(deploy/tools/server-options.json)")
    if w.cfg is not None and not problems:
        w.eff = eff
    return w
