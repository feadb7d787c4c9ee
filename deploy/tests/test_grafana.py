"""Grafana dashboards: JSON, panels, and the PromQL they send (after Grafana's interpolation)."""
from __future__ import annotations

import json

import pytest
from conftest import check

import deploylib as dl


def load(dashboard) -> dict:
    try:
        return json.loads(dashboard.read_text())
    except json.JSONDecodeError as e:
        pytest.fail(f"{dashboard.name}: {e}", pytrace=False)


def panels(dash: dict) -> list[dict]:
    out = []

    def walk(ps):
        for p in ps:
            out.append(p)
            walk(p.get("panels", []))
    walk(dash.get("panels", []))
    return out


def queries(dash: dict) -> list[str]:
    """The PromQL of every panel target and query variable, interpolated as Grafana does."""
    variables = {}
    raw, var_queries = [], []
    for v in dash.get("templating", {}).get("list", []):
        variables[v.get("name", "")] = "5m" if v.get("type") == "interval" else "x"
        q = v.get("query")
        if isinstance(q, dict):
            q = q.get("query")
        if v.get("type") == "query" and q:
            var_queries += dl.grafana_query_exprs(q)
    for p in panels(dash):
        raw += [t["expr"] for t in p.get("targets", []) if t.get("expr")]
    return [dl.grafana_interpolate(e, variables) for e in raw + var_queries]


def test_dashboard_parses(dashboard):
    load(dashboard)


def test_dashboard_panels(dashboard):
    """Every non-row panel has targets and a gridPos; panel ids are unique; uid and title set."""
    dash = load(dashboard)
    problems, ids = [], []
    for p in panels(dash):
        ids.append(p.get("id"))
        if p.get("type") != "row":
            if not p.get("targets"):
                problems.append(f"panel {p.get('title')!r} has no targets")
            if "gridPos" not in p:
                problems.append(f"panel {p.get('title')!r} has no gridPos")
    if len(ids) != len(set(ids)):
        problems.append("panel ids are not unique")
    if not dash.get("uid") or not dash.get("title"):
        problems.append("dashboard needs uid and title")
    check(problems)


def test_dashboard_metric_names(dashboard, recorded):
    """Every query parses as PromQL and uses only documented metrics and defined recordings."""
    exprs = queries(load(dashboard))
    assert exprs, "no queries"
    check(dl.metric_name_problems(dashboard.name, exprs, recorded))


def test_dashboard_fleet_coverage(dashboard):
    """The dashboard shows requests, latency, queue, batch, step time, device memory, bundle."""
    used = set()
    for e in queries(load(dashboard)):
        try:
            used |= {dl.strip_metric_suffix(n, ("_bucket", "_sum", "_count", "_total"))
                     for n in dl.promql_metric_names(e)}
        except ValueError:
            pass  # reported by test_dashboard_metric_names
    check([f"dashboard shows nothing of {w}" for w in dl.DASHBOARD_COVERS if w not in used])
