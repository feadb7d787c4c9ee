"""Kubernetes: every overlay renders, validates against the schemas, and its objects agree with
each other, with server.toml (keys from deploy/tools/server-options.json), with the
prometheus-adapter rule and with deploy/prometheus/rules."""
from __future__ import annotations

import json
import os
import tempfile

import pytest
import yaml
from conftest import check, check_run, missing

import deploylib as dl


# --- inputs that are not overlays -----------------------------------------------------------
def test_overlays_exist():
    assert dl.overlay_names(), "no deploy/k8s/overlays/*/kustomization.yaml"


def test_server_options_file():
    """deploy/tools/server-options.json (kept equal to ServerArgs by a Rust test) has the keys
    every deployment sets, and each CVP_* variable names a key."""
    doc = json.loads(dl.SERVER_OPTIONS.read_text())
    keys, env = set(doc["toml_keys"]), doc["env"]
    problems = [f"required key {k} is not a server option" for k in sorted(dl.REQUIRED_TOML_KEYS - keys)]
    problems += [f"env {e} -> {k}: not a TOML key" for e, k in sorted(env.items()) if k not in keys]
    problems += [f"env {e} does not start with CVP_" for e in sorted(env) if not e.startswith("CVP_")]
    check(problems)


def test_adapter_rules():
    """prometheus-adapter rules.yaml and values.yaml agree, map namespace/pod to resources, and
    their queries (templates filled as the adapter fills them) parse as PromQL."""
    ad = dl.adapter_rules()
    assert ad.names, "the adapter exposes no metric"
    check(ad.problems)


def test_adapter_queries_use_documented_metrics(recorded):
    check(dl.metric_name_problems("prometheus-adapter", dl.adapter_rules().exprs, recorded))


# --- per overlay ---------------------------------------------------------------------------
def test_renders(overlay):
    r = dl.render(overlay)
    if not r.ok and dl.render_command() is None:
        missing("kubectl (or $KUSTOMIZE)")
    if not r.ok:
        pytest.fail(f"kustomize build deploy/k8s/overlays/{overlay} failed:\n{r.output}", pytrace=False)
    assert r.objs, "renders no objects"


def test_objects_validate(rendered, kubernetes_validate):
    """Every object validates against the Kubernetes JSON schemas (kubernetes-validate, strict,
    every K8S_VERSIONS), or, for the Prometheus Operator kinds, against deploy/k8s/schemas."""
    import jsonschema

    crds = dl.load_crd_schemas()
    problems = []
    for obj in rendered.objs:
        ident = f"{obj.get('kind')}/{obj.get('metadata', {}).get('name')}"
        key = (obj.get("apiVersion"), obj.get("kind"))
        if key in crds:
            v = jsonschema.Draft202012Validator(crds[key])
            for err in sorted(v.iter_errors(obj), key=lambda e: list(e.path)):
                problems.append(f"{ident}: {'/'.join(map(str, err.path))}: {err.message}")
            continue
        for ver in dl.k8s_versions():
            try:
                kubernetes_validate.validate(obj, ver, strict=True)
            except kubernetes_validate.ValidationError as e:
                problems.append(f"{ident} (k8s {ver}): {'/'.join(map(str, e.path))}: {e.message}")
            except kubernetes_validate.SchemaNotFoundError as e:
                problems.append(f"{ident}: {e.message}; add a schema to deploy/k8s/schemas")
    check(problems)


def test_config_mounted_and_known(workload):
    """The Deployment's selector matches its pods; a ConfigMap with server.toml is mounted at
    /etc/cvp and passed with --config; its keys are server options (the rendered ConfigMap, as
    shipped: a cross-check of the Rust test that loads each server.toml) and the required ones;
    the container's CVP_* variables are the server's."""
    problems = workload.config_problems + workload.env_problems
    if not dl.labels_match(workload.dep["spec"]["selector"], workload.pod_labels):
        problems.append("Deployment selector does not match its pod template labels")
    check(problems)


def test_probes_ports_and_drain(workload, eff):
    """Named container ports = listen/metrics_listen ports; gRPC startup/readiness/liveness
    probes on the gRPC port; preStop sleep; terminationGracePeriodSeconds > preStop + drain;
    liveness does not restart a draining replica."""
    c, problems = workload.c, []
    grpc_port, metrics_port = dl.port_of(eff["listen"]), dl.port_of(eff["metrics_listen"])
    drain = int(eff["drain_grace_seconds"])
    cports = workload.cports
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
        elif pr["grpc"].get("service", "") not in dl.HEALTH_SERVICES:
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
    tgps = workload.spec.get("terminationGracePeriodSeconds", 30)
    if sleep is not None and tgps <= sleep + drain:
        problems.append(f"terminationGracePeriodSeconds {tgps} <= preStop {sleep} s + drain grace {drain} s")
    lv = c.get("livenessProbe", {})
    if lv and lv.get("periodSeconds", 10) * lv.get("failureThreshold", 3) <= (sleep or 0) + drain:
        problems.append("liveness probe would restart a draining replica (period*failureThreshold <= preStop + drain)")
    check(problems)


def test_security_resources_device_bundle(workload, eff):
    """Non-root, no privilege escalation; cpu/memory requests and a memory limit; a cuda device
    gets a GPU limit, the GPU toleration and a node selector/affinity, cpu none; mounted PVCs
    are rendered; the bundle is baked in the image or on a mounted volume."""
    spec, c, problems = workload.spec, workload.c, []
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
    pvcs = {dl.name(o) for o in workload.by_kind.get("PersistentVolumeClaim", [])}
    for mp, mnt in workload.mounts.items():
        v = workload.vols.get(mnt["name"])
        if v is None:
            problems.append(f"volumeMount {mp} has no volume {mnt['name']}")
        elif "persistentVolumeClaim" in v and v["persistentVolumeClaim"]["claimName"] not in pvcs:
            problems.append(f"volume {mnt['name']} uses PVC {v['persistentVolumeClaim']['claimName']}, which is not rendered")
    bundle = str(eff["bundle"])
    if not bundle.startswith("/opt/cvp/bundles/") and \
            not any(bundle.startswith(mp.rstrip("/") + "/") for mp in workload.mounts):
        problems.append(f"bundle {bundle} is neither baked in the image (/opt/cvp/bundles) nor on a mounted volume")
    check(problems)


def test_services_and_pdb(workload):
    """A headless and a ClusterIP Service, both selecting the pods and targeting container
    ports; the headless one does not publish not-ready (draining) pods; a PDB selects the pods."""
    problems, cports = [], workload.cports
    svcs = workload.by_kind.get("Service", [])
    headless = [s for s in svcs if s["spec"].get("clusterIP") == "None"]
    if not headless:
        problems.append("no headless Service (clusterIP: None) for client-side balancing")
    if not [s for s in svcs if s["spec"].get("clusterIP") != "None"]:
        problems.append("no ClusterIP Service")
    for s in svcs:
        if not dl.labels_match(s["spec"].get("selector", {}), workload.pod_labels):
            problems.append(f"Service {dl.name(s)} selector does not match the pods")
        for p in s["spec"].get("ports", []):
            tp = p.get("targetPort", p["port"])
            if (isinstance(tp, str) and tp not in cports) or (isinstance(tp, int) and tp not in cports.values()):
                problems.append(f"Service {dl.name(s)} port {p.get('name')} targets {tp}, not a container port")
        if s in headless and s["spec"].get("publishNotReadyAddresses"):
            problems.append(f"headless Service {dl.name(s)} publishes not-ready (draining) pods")
    pdbs = workload.by_kind.get("PodDisruptionBudget", [])
    if not pdbs:
        problems.append("no PodDisruptionBudget")
    for p in pdbs:
        if not dl.labels_match(p["spec"]["selector"], workload.pod_labels):
            problems.append(f"PodDisruptionBudget {dl.name(p)} selector does not match the pods")
    check(problems)


def test_limits(eff):
    """max_queue / max_batch_factors (with the container's CVP_* env) are integers >= 1: the fill
    rules divide by what the server exports, so any valid value works."""
    check(dl.limit_problems(eff, "server.toml (with the container's CVP_* env)"))


# --- per rendered object of the monitoring component -----------------------------------------
@pytest.mark.kind("HorizontalPodAutoscaler")
def test_hpa(k8s_obj):
    """The HPA scales the Deployment (which then sets no replicas) on a metric the
    prometheus-adapter rule exposes."""
    overlay, hpa = k8s_obj
    w = dl.workload(dl.render(overlay).objs)
    problems = []
    ref = hpa["spec"]["scaleTargetRef"]
    if (ref.get("kind"), ref.get("name")) != ("Deployment", dl.name(w.dep)):
        problems.append(f"scaleTargetRef {ref} is not Deployment/{dl.name(w.dep)}")
    if "replicas" in w.dep["spec"]:
        problems.append("Deployment sets spec.replicas although an HPA scales it")
    adapter = dl.adapter_rules().names
    for met in hpa["spec"].get("metrics", []):
        if met["type"] == "Pods":
            mn = met["pods"]["metric"]["name"]
            if mn not in adapter:
                problems.append(f"HPA metric {mn} is not exposed by deploy/k8s/prometheus-adapter/rules.yaml")
    check(problems)


@pytest.mark.kind("ServiceMonitor")
def test_servicemonitor(k8s_obj):
    """The ServiceMonitor selects a Service, scrapes one of its ports, with job=cvp-server."""
    overlay, sm = k8s_obj
    svcs = dl.workload(dl.render(overlay).objs).by_kind.get("Service", [])
    problems = []
    sel = [s for s in svcs if dl.labels_match(sm["spec"]["selector"], s["metadata"].get("labels", {}))]
    if not sel:
        problems.append("selects no Service")
    for s in sel:
        pnames = {p.get("name") for p in s["spec"].get("ports", [])}
        for ep in sm["spec"]["endpoints"]:
            if ep.get("port") not in pnames:
                problems.append(f"endpoint port {ep.get('port')} is not a port of Service {dl.name(s)}")
        jl = sm["spec"].get("jobLabel")
        job = s["metadata"].get("labels", {}).get(jl) if jl else dl.name(s)
        if job != dl.JOB:
            problems.append(f"job label would be {job!r}, the alert rules expect {dl.JOB!r}")
    check(problems)


@pytest.mark.kind("PrometheusRule")
def test_prometheusrule_equals_rules(k8s_obj, rule_groups):
    """The PrometheusRule carries exactly deploy/prometheus/rules/*.yml."""
    _, pr = k8s_obj
    if pr["spec"]["groups"] != rule_groups:
        pytest.fail("spec.groups differ from deploy/prometheus/rules/*.yml "
                    "(regenerate: scripts/check-deploy.sh --update-prometheusrule)", pytrace=False)


@pytest.mark.kind("PrometheusRule")
def test_prometheusrule_promtool(k8s_obj, promtool):
    """The PrometheusRule's groups pass `promtool check rules`."""
    _, pr = k8s_obj
    with tempfile.NamedTemporaryFile("w", suffix=".yml", delete=False) as f:
        yaml.safe_dump({"groups": pr["spec"]["groups"]}, f)
    try:
        p = dl.run([promtool, "check", "rules", f.name])
    finally:
        os.unlink(f.name)
    check_run(p)
