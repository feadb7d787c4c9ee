import contextlib
import os
import socket
import subprocess
import sys
import time

import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory):
    """A random-weight bundle with the demo bundle's exact interfaces (no training)."""
    from cvp_train import export, train
    from cvp_train.models import ClipDiT, Decoder, Encoder, InverseDynamics

    torch.manual_seed(0)
    cfg = train.smoke_config()
    cfg.clip_frames = 4
    enc, dec = Encoder(cfg.latent_channels, 8), Decoder(cfg.latent_channels, 8)
    online = ClipDiT(cfg.latent_shape, cfg.clip_frames, 16, 1, 2, cfg.train_steps)
    ema = ClipDiT(cfg.latent_shape, cfg.clip_frames, 16, 1, 2, cfg.train_steps)
    # non-zero output layers so that the denoiser depends on its input
    for m in (online, ema):
        for p in m.parameters():
            with torch.no_grad():
                p.add_(0.05 * torch.randn_like(p))
    idm = InverseDynamics(16 * 4, 8, 16)
    out = str(tmp_path_factory.mktemp("bundle"))
    export.write_bundle(out, enc, dec, online, ema, idm, cfg, {"note": 0.0}, name="tiny", default_steps=10)
    return out


REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def server_bin():
    """CVP_SERVER_BIN, else target/release or target/debug/cvp-server; None when none is built."""
    env = os.environ.get("CVP_SERVER_BIN")
    if env:
        return env
    for prof in ("release", "debug"):
        p = os.path.join(REPO, "target", prof, "cvp-server")
        if os.path.exists(p):
            return p
    return None


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running_server(bundle, *args):
    """cvp-server on `bundle` at a free loopback port with `args`, until it is ready; yields a
    GrpcBackend connected to it (skips the test when no binary is built)."""
    binary = server_bin()
    if binary is None:
        pytest.skip("cvp-server is not built")
    port = free_port()
    log = open(os.path.join(bundle, "..", f"server-{port}.log"), "w")
    proc = subprocess.Popen([binary, "--bundle", bundle, "--listen", f"127.0.0.1:{port}", *args], stdout=log, stderr=subprocess.STDOUT)
    try:
        from cvp_train.benchmark import GrpcBackend

        deadline = time.time() + 180
        be = None
        while time.time() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"cvp-server exited ({proc.returncode}); see {log.name}")
            try:
                be = GrpcBackend(f"127.0.0.1:{port}")
                break
            except Exception:
                time.sleep(0.5)
        if be is None:
            pytest.fail("cvp-server did not become ready")
        yield be
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
