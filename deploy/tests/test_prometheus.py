"""Prometheus: rules and scrape config (promtool), metric names and the fill rules (PromQL AST)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
import yaml
from conftest import check, check_run

import deploylib as dl


def test_docs_metric_table():
    """docs/operations.md has the metric table every name check below compares with."""
    documented = dl.documented_metrics()
    assert documented, "no metric table (| `cvp_...` | counter/gauge/histogram |) in docs/operations.md"


def test_promtool_check_rules(promtool, rule_file):
    p = dl.run([promtool, "check", "rules", str(rule_file)])
    check_run(p)


def test_promtool_check_config(promtool):
    """prometheus.yml passes `promtool check config`. Debian's prometheus is built without
    Kubernetes service discovery: then each kubernetes_sd_configs block is checked by shape and
    swapped for a static one (same job, same relabelling) for promtool."""
    cfg = dl.PROM / "prometheus.yml"
    if dl.promtool_has_kubernetes_sd(promtool):
        p = dl.run([promtool, "check", "config", str(cfg)])
        check_run(p)
        return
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
        os.symlink(dl.PROM / "rules", Path(d) / "rules")
        p = dl.run([promtool, "check", "config", str(tmp)])
        if p.returncode != 0:
            problems.append(p.stdout + p.stderr)
    check(problems)


def test_promtool_test_rules(promtool):
    tests = sorted((dl.PROM / "tests").glob("*.yml"))
    assert tests, "no deploy/prometheus/tests/*.yml"
    p = dl.run([promtool, "test", "rules"] + [str(t) for t in tests], cwd=dl.PROM / "tests")
    check_run(p)


def test_rules_use_documented_metrics(rule_file, recorded):
    """Every rule's expression parses and selects only documented metrics, series Prometheus
    makes, or recording rules defined in deploy/prometheus/rules; recordings are named
    level:metric:operations."""
    groups = yaml.safe_load(rule_file.read_text()).get("groups", [])
    exprs = [r["expr"] for g in groups for r in g["rules"]]
    problems = dl.metric_name_problems(rule_file.name, exprs, recorded)
    problems += [f"recording rule {r['record']} does not follow level:metric:operations"
                 for g in groups for r in g["rules"] if "record" in r and r["record"].count(":") != 2]
    check(problems)


@pytest.mark.parametrize("record", sorted(dl.FILL_RULES))
def test_fill_rule_divides_by_exported_limit(record, rule_groups):
    """The fills divide by the limit each replica exports (cvp_max_queue,
    cvp_max_batch_factors) and contain no number: a constant divisor would have to follow every
    server.toml by hand (and is wrong while replicas differ)."""
    gauge = dl.FILL_RULES[record]
    records = {r["record"]: r["expr"] for g in rule_groups for r in g["rules"] if "record" in r}
    assert record in records, f"no recording rule {record}"
    expr = records[record]
    problems = []
    if dl.documented_metrics().get(gauge) != "gauge":
        problems.append(f"{gauge} is not a gauge in docs/operations.md's metric table")
    if gauge not in dl.promql_metric_names(expr):
        problems.append(f"{record} does not divide by {gauge}: {expr}")
    nums = dl.promql_numbers(expr)
    if nums:
        problems.append(f"{record} has hard-coded numbers {nums} (divide by {gauge} instead): {expr}")
    check(problems)


def test_alerts_and_job(rule_groups):
    """The required alerts exist, every alert has a severity and a summary; prometheus.yml has
    the job the rules select."""
    problems = []
    alerts = {r["alert"]: r for g in rule_groups for r in g["rules"] if "alert" in r}
    problems += [f"no alert {want}" for want in dl.REQUIRED_ALERTS if want not in alerts]
    for a in alerts.values():
        if "severity" not in a.get("labels", {}):
            problems.append(f"alert {a['alert']} has no severity label")
        if not a.get("annotations", {}).get("summary"):
            problems.append(f"alert {a['alert']} has no summary")
    jobs = {sc["job_name"] for sc in yaml.safe_load((dl.PROM / "prometheus.yml").read_text())["scrape_configs"]}
    if dl.JOB not in jobs:
        problems.append(f"prometheus.yml has no job {dl.JOB}")
    check(problems)
