"""The Dockerfile (read with BuildKit's parser), .dockerignore and the image's server.toml."""
from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from conftest import check, check_run

import deploylib as dl


def test_stages(stages):
    """Stages builder, client and runtime; runtime last, so it is the default target."""
    names = [s.name for s in stages]
    assert names[-1:] == ["runtime"] and {"builder", "client"} <= set(names), f"stages are {names}"


def test_builder_runs_ci_scripts(stage_by_name):
    """The builder RUNs scripts/setup-venv.sh and scripts/build.sh --release."""
    builder = stage_by_name.get("builder")
    assert builder, "no stage builder"
    runs = [dl.shell_words(c) for c in builder.of("RUN")]
    problems = []
    if not any(dl.runs(w, "scripts/setup-venv.sh") for w in runs):
        problems.append("builder does not RUN scripts/setup-venv.sh")
    if not any(dl.runs(w, "scripts/build.sh", "--release") for w in runs):
        problems.append("builder does not RUN scripts/build.sh --release")
    check(problems)


def test_venv_layer_copies_what_setup_venv_sources(stage_by_name):
    """The COPYs before the builder's RUN of scripts/setup-venv.sh bring every repo script it
    reaches (scripts/net.sh, scripts/env.sh …): that layer is built before `COPY . .`."""
    builder = stage_by_name.get("builder")
    assert builder, "no stage builder"
    copied, run_at = set(), None
    for c in builder.of("COPY", "RUN"):
        if c.cmd.upper() == "RUN":
            if dl.runs(dl.shell_words(c), "scripts/setup-venv.sh"):
                run_at = c.start_line
                break
            continue
        copied.update(c.value[:-1])
    assert run_at is not None, "builder does not RUN scripts/setup-venv.sh"
    if "." in copied or "./" in copied:
        return
    needed = {"scripts/setup-venv.sh"} | dl.scripts_reached(dl.ROOT / "scripts/setup-venv.sh")
    check([f"line {run_at}: RUN scripts/setup-venv.sh needs {s}, not COPYed before it"
           for s in sorted(needed - copied)])


def test_ci_runs_the_same_scripts():
    """.ci/run reaches the set-up and build scripts the image build runs."""
    ci = dl.ROOT / ".ci/run"
    assert ci.exists(), ".ci/run does not exist"
    reached = dl.scripts_reached(ci)
    check([f".ci/run never reaches {s}" for s in dl.CI_SCRIPTS if s not in reached])


def test_copy_sources_exist_and_are_in_context(stages):
    """Every COPY/ADD source exists and is not excluded by .dockerignore; --from names an
    earlier stage; no URLs."""
    pats = dl.dockerignore_patterns()
    names = [s.name for s in stages]
    problems, n = [], 0
    for i, s in enumerate(stages):
        for c in s.of("COPY", "ADD"):
            heredocs = {h.name for h in c.heredocs}
            srcs = [v for v in c.value[:-1] if v.lstrip("<-") not in heredocs]
            frm = dl.flags(c).get("from")
            for src in srcs:
                n += 1
                where = f"line {c.start_line}: {c.cmd.upper()}"
                if frm is not None:
                    if frm.lower() not in names[:i]:
                        problems.append(f"{where} --from={frm}: no earlier stage of that name")
                    continue
                if "://" in src:
                    problems.append(f"{where} from a URL is not allowed: {src}")
                    continue
                if src in (".", "./"):
                    continue
                if not list(dl.ROOT.glob(src)):
                    problems.append(f"{where} source {src} does not exist in the repo")
                elif dl.dockerignored(src, pats):
                    problems.append(f"{where} source {src} is excluded by .dockerignore")
    assert n, "no COPY sources found"
    check(problems)


def test_build_context():
    """What the builder's `COPY . .` must bring (workspace, scripts, demo bundle) is in the
    context; target/, .venv/ and .git/ are not."""
    pats = dl.dockerignore_patterns()
    needed = ["Cargo.toml", "Cargo.lock", "scripts/env.sh", "scripts/setup-venv.sh",
              "scripts/build.sh", "deploy/docker/stage-runtime.sh", "deploy/docker/server.toml",
              "bundles/demo/bundle.toml"]
    problems = []
    try:
        ws = tomllib.loads((dl.ROOT / "Cargo.toml").read_text()).get("workspace", {})
        needed += [f"{m}/Cargo.toml" for m in ws.get("members", [])]
    except (OSError, tomllib.TOMLDecodeError) as e:
        problems.append(f"Cargo.toml: {e}")
    for p in needed:
        if not (dl.ROOT / p).exists():
            problems.append(f"{p} does not exist (the image build needs it)")
        elif dl.dockerignored(p, pats):
            problems.append(f"{p} is excluded by .dockerignore (the image build needs it)")
    for p in ("target/release/cvp-server", ".venv/bin/python", ".git/HEAD"):
        if not dl.dockerignored(p, pats):
            problems.append(f".dockerignore does not exclude {p.split('/')[0]}/")
    check(problems)


def test_user_healthcheck_entrypoint_ports(stage_by_name):
    """Non-root numeric USER in client and runtime; runtime: HEALTHCHECK through
    `cvp-client health` (gRPC health), ENTRYPOINT cvp-server, EXPOSE 50051 and 9400; the client
    copies no libtorch/CUDA files."""
    problems = []
    for sname in ("client", "runtime"):
        st = stage_by_name.get(sname)
        if not st:
            problems.append(f"no stage {sname}")
            continue
        users = [c.value[0] for c in st.of("USER")]
        if not users:
            problems.append(f"stage {sname}: no USER")
            continue
        user, _, group = users[-1].partition(":")
        if user in ("0", "root"):
            problems.append(f"stage {sname}: last USER is root")
        elif not (user.isdigit() and int(user) > 0 and (not group or group.isdigit())):
            problems.append(f"stage {sname}: USER {users[-1]} is not numeric (runAsNonRoot cannot verify names)")
    rt = stage_by_name.get("runtime")
    if rt:
        hc = rt.of("HEALTHCHECK")
        if not hc or not dl.runs(dl.shell_words(hc[-1]), "cvp-client", "health"):
            problems.append("runtime: HEALTHCHECK does not run `cvp-client health` (gRPC health)")
        ep = rt.of("ENTRYPOINT")
        if not ep or not any(Path(w).name == "cvp-server" for w in dl.shell_words(ep[-1])):
            problems.append("runtime: ENTRYPOINT is not cvp-server")
        exposed = {p.split("/")[0] for c in rt.of("EXPOSE") for p in c.value}
        problems += [f"runtime: port {p} not EXPOSEd" for p in ("50051", "9400") if p not in exposed]
    client = stage_by_name.get("client")
    if client:
        for c in client.of("COPY", "ADD"):
            for path in c.value:
                if any(s in path for s in ("torch", ".venv", "/opt/cvp/lib", "/opt/nvidia", "/stage/opt")):
                    problems.append(f"client: line {c.start_line} copies {path}: "
                                    "the client image must not have libtorch/CUDA files")
    check(problems)


def test_baked_server_toml():
    """deploy/docker/server.toml (the image's /etc/cvp/server.toml): known keys (from
    deploy/tools/server-options.json), the required ones, the EXPOSEd ports, a baked bundle,
    limits >= 1."""
    where = "deploy/docker/server.toml"
    try:
        cfg = tomllib.loads((dl.DEPLOY / "docker/server.toml").read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        pytest.fail(f"{where}: {e}", pytrace=False)
    problems = dl.config_key_problems(cfg, where)
    if str(cfg.get("listen", "")).rsplit(":", 1)[-1] != "50051":
        problems.append(f"{where}: listen port is not 50051 (HEALTHCHECK default)")
    if str(cfg.get("metrics_listen", "")).rsplit(":", 1)[-1] != "9400":
        problems.append(f"{where}: metrics port is not 9400 (EXPOSE)")
    if not str(cfg.get("bundle", "")).startswith("/opt/cvp/bundles/"):
        problems.append(f"{where}: bundle is not under /opt/cvp/bundles")
    problems += dl.limit_problems(cfg, where)
    check(problems)


def test_ld_library_path(stage_by_name):
    """The runtime's LD_LIBRARY_PATH has /opt/cvp/lib and, compared with the project venv's
    torch wheel, every nvidia/*/lib dir as /opt/nvidia/<pkg>/lib."""
    rt = stage_by_name.get("runtime")
    assert rt, "no stage runtime"
    env = {}
    for c in rt.of("ENV"):
        env.update(dl.env_pairs(c))
    assert "LD_LIBRARY_PATH" in env, "runtime sets no LD_LIBRARY_PATH"
    llp = env["LD_LIBRARY_PATH"].split(":")
    assert "/opt/cvp/lib" in llp, f"LD_LIBRARY_PATH has no /opt/cvp/lib: {llp}"
    site = dl.site_packages()
    if site is None or not (site / "nvidia").is_dir():
        pytest.skip("no local .venv with torch to compare the nvidia/*/lib dirs with")
    want = [f"/opt/nvidia/{d.parent.name}/lib" for d in sorted((site / "nvidia").glob("*/lib")) if d.is_dir()]
    check([f"LD_LIBRARY_PATH lacks {w} (the wheel has {dl.rel(site)}/nvidia/{w.split('/')[3]}/lib)"
           for w in want if w not in llp])


def test_hadolint(hadolint):
    cfg = dl.DEPLOY / "docker/hadolint.yaml"
    cmd = [hadolint, "--no-color"] + (["--config", str(cfg)] if cfg.exists() else []) + [str(dl.DOCKERFILE)]
    p = dl.run(cmd)
    check_run(p)
