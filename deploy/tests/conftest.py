"""Offline checks of the deployment files, as pytest modules (entry point: scripts/check-deploy.sh).

Tools: $KUBECTL, $PROMTOOL, $HADOLINT (and $KUSTOMIZE, instead of `kubectl kustomize`), looked up
in the running venv's bin first, then on PATH. A missing tool skips the tests that need it, with
the reason; with CVP_DEPLOY_REQUIRE_TOOLS=1 (scripts/check-deploy.sh sets it) they fail instead.
Other knobs: K8S_VERSIONS (default 1.30.0,1.37.0), CVP_SITE_PACKAGES (the project venv's
site-packages, default .venv's), CHECK_DEPLOY_OUT (keep the rendered overlays there).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import deploylib as dl  # noqa: E402

INSTALL_HINT = "scripts/install-deploy-tools.sh installs it"


def missing(what: str) -> None:
    """Skip (or, with CVP_DEPLOY_REQUIRE_TOOLS=1, fail) for a tool that is not there."""
    msg = f"{what} not found ({INSTALL_HINT})"
    if os.environ.get("CVP_DEPLOY_REQUIRE_TOOLS") == "1":
        pytest.fail(msg, pytrace=False)
    pytest.skip(msg)


def check(problems: list[str]) -> None:
    """Fail with every problem listed, not just the first."""
    if problems:
        pytest.fail("\n".join(str(p).rstrip() for p in problems), pytrace=False)


def check_run(p) -> None:
    """Fail with a command's output when it exited non-zero."""
    if p.returncode != 0:
        pytest.fail(f"{' '.join(map(str, p.args))}: exit {p.returncode}\n{p.stdout}{p.stderr}", pytrace=False)


def tool(env: str, name: str, what: str) -> str:
    """The tool `env` names, else `name` on PATH; missing (skip or fail) naming `what`."""
    p = dl.find_tool(env, name)
    if not p:
        missing(what)
    return p


@pytest.fixture(scope="session")
def promtool() -> str:
    return tool("PROMTOOL", "promtool", "promtool (Debian package prometheus)")


@pytest.fixture(scope="session")
def hadolint() -> str:
    return tool("HADOLINT", "hadolint", "hadolint")


@pytest.fixture(scope="session")
def kubernetes_validate():
    try:
        import kubernetes_validate
    except ImportError:
        missing("the Python package kubernetes-validate")
    return kubernetes_validate


@pytest.fixture(scope="session")
def rule_groups() -> list[dict]:
    return dl.load_rule_groups()


@pytest.fixture(scope="session")
def recorded(rule_groups) -> set[str]:
    return dl.recorded_names(rule_groups)


@pytest.fixture(scope="session")
def stages() -> list[dl.Stage]:
    if not dl.DOCKERFILE.exists():
        pytest.fail("no Dockerfile at the repo root", pytrace=False)
    return dl.dockerfile_stages()


@pytest.fixture(scope="session")
def stage_by_name(stages) -> dict[str, dl.Stage]:
    return {s.name: s for s in stages}


# --- Kubernetes: parametrised over the overlays, and over the objects of some kinds ---------------
def rendered_or_skip(overlay: str) -> dl.Rendered:
    r = dl.render(overlay)
    if not r.ok:
        if dl.render_command() is None:
            missing("kubectl (or $KUSTOMIZE)")
        pytest.skip(f"overlay {overlay} does not render (see test_renders[{overlay}])")
    return r


@pytest.fixture
def rendered(overlay) -> dl.Rendered:
    return rendered_or_skip(overlay)


@pytest.fixture
def workload(rendered) -> dl.Workload:
    try:
        return dl.workload(rendered.objs)
    except ValueError as e:
        pytest.fail(str(e), pytrace=False)


@pytest.fixture
def eff(workload) -> dict:
    """server.toml with the container's CVP_* env applied."""
    if workload.eff is None:
        pytest.skip("no usable server.toml (see test_config_mounted_and_known)")
    return workload.eff


def pytest_generate_tests(metafunc):
    if "overlay" in metafunc.fixturenames:
        metafunc.parametrize("overlay", dl.overlay_names())
    if "rule_file" in metafunc.fixturenames:
        files = dl.rule_files()
        metafunc.parametrize("rule_file", files, ids=[f.name for f in files])
    if "dashboard" in metafunc.fixturenames:
        files = sorted(dl.GRAFANA.glob("*.json"))
        metafunc.parametrize("dashboard", files, ids=[f.name for f in files])
    # k8s_obj: (overlay, object) for every rendered object of the kind the test's
    # @pytest.mark.kind names, e.g. test_hpa[gpu:cvp-server].
    if "k8s_obj" in metafunc.fixturenames:
        kind = metafunc.definition.get_closest_marker("kind").args[0]
        params = []
        for ov in dl.overlay_names():
            r = dl.render(ov)
            for o in r.objs:
                if o.get("kind") == kind:
                    params.append(pytest.param((ov, o), id=f"{ov}:{dl.name(o)}"))
        if not params:
            reason = (f"no {kind} rendered: kubectl (or $KUSTOMIZE) not found ({INSTALL_HINT})"
                      if dl.render_command() is None else f"no overlay renders a {kind}")
            params = [pytest.param(None, id="none", marks=pytest.mark.skip(reason=reason))]
        metafunc.parametrize("k8s_obj", params)


def pytest_configure(config):
    config.addinivalue_line("markers", "kind(name): parametrise k8s_obj over rendered objects of that kind")
