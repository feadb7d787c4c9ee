"""Parity: cvp-server (Rust) vs the Python reference sampler, same bundle, seed and options.

Starts the server binary (CVP_SERVER_BIN, else target/release or target/debug/cvp-server) on a
random-weight bundle with the demo interfaces; skipped when no binary is built.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import running_server
from cvp_train import reference as ref

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


@pytest.fixture(scope="module", params=["tiny-dit", "mlp-silu-traced"])
def parity_bundle(request, tiny_bundle, tmp_path_factory):
    """Two denoiser architectures: the demo's DiT (scripted) and a traced SiLU MLP."""
    if request.param == "tiny-dit":
        return tiny_bundle
    out = str(tmp_path_factory.mktemp("mlp") / "bundle")
    subprocess.run([sys.executable, os.path.join(REPO, "scripts", "make-random-bundle.py"), out,
                    "--denoiser", "mlp-silu-traced", "--seed", "3", "--image-size", "64"], check=True, stdout=subprocess.DEVNULL)
    return out


@pytest.fixture(scope="module")
def server(parity_bundle):
    with running_server(parity_bundle, "--metrics-listen", "off", "--threads", "1") as be:
        yield be


@pytest.mark.parametrize("factors,steps,seed", [(3, 12, 7), (2, 5, 2**63 + 12345), (1, 3, 0)])
def test_latent_plan_parity(server, parity_bundle, factors, steps, seed):
    from cvp_train.parity import compare

    b = ref.Bundle(parity_bundle)
    g_ = torch.Generator().manual_seed(factors)
    s = torch.randn(b.latent_shape, generator=g_)
    g = torch.randn(b.latent_shape, generator=g_)
    for r in compare(server, b, s, g, ["sync_async", "sync", "async", "diffcollage", "unguided"], factors, steps, 0.6, 0.6, seed):
        # the same arithmetic in the same order on both sides (docs/sampler.md): bit-identical
        assert r["relative_difference"] == 0.0, r
        assert r["actions_max_abs_difference"] <= 1e-3, r
        assert abs(r["server_boundary_residual"] - r["reference_boundary_residual"]) <= 1e-5 + 1e-3 * r["reference_boundary_residual"], r


def test_image_path_parity(server, parity_bundle):
    from cvp_train import world
    from cvp_train.benchmark import png_bytes
    from cvp_train.parity import compare

    b = ref.Bundle(parity_bundle)
    rng = np.random.default_rng(0)
    sp, gp = world.sample_task(rng, 0, 2)
    pngs = (png_bytes(world.render(world.initial_state(sp))), png_bytes(world.render(world.goal_state(gp))))
    for r in compare(server, b, None, None, ["sync_async", "diffcollage"], 3, 8, 0.6, 0.6, 99, images=pngs):
        assert r["relative_difference"] <= 1e-4, r


def test_a_grpcio_client_may_compress_with_gzip(server, parity_bundle):
    """grpcio's `compression=Gzip` (requests) and its default accept-encoding (responses): the same
    plan as uncompressed; `deflate`, which tonic lacks, is UNIMPLEMENTED and names the encoding."""
    import grpc

    pb = server.pb
    b = ref.Bundle(parity_bundle)
    n = int(np.prod(b.latent_shape))

    def latent(v):
        return pb.Observation(latent=pb.Tensor(shape=list(b.latent_shape), data=[v] * n))

    req = pb.PlanRequest(start=latent(-0.5), goal=latent(0.5), options=pb.PlanOptions(factors=2, sampling_steps=3, seed=1))
    plain = server.stub.PlanOnce(req, timeout=120)
    gz = server.stub.PlanOnce(req, timeout=120, compression=grpc.Compression.Gzip)
    assert list(gz.latent_plan.data) == list(plain.latent_plan.data)
    events = list(server.stub.Plan(req, timeout=120, compression=grpc.Compression.Gzip))
    assert events[-1].WhichOneof("event") == "result"
    with pytest.raises(grpc.RpcError) as e:
        server.stub.PlanOnce(req, timeout=120, compression=grpc.Compression.Deflate)
    assert e.value.code() == grpc.StatusCode.UNIMPLEMENTED, e.value
    assert "deflate" in e.value.details(), e.value.details()


@pytest.mark.parametrize("body", [b"\xff\xff\xff\xff", b"\x0a\x05\x0a\x03ab", b"\x22\x02\xc3\x28", b"\x08"],
                         ids=["garbage", "truncated", "request_id-not-utf8", "wrong-wire-type"])
def test_malformed_protobuf_is_invalid_argument(server, body):
    """Raw bytes that do not decode as a PlanRequest: INVALID_ARGUMENT naming the cause (tonic's
    codec says INTERNAL; the server rewrites it), on both methods; the server keeps serving."""
    import grpc

    for method, call in [("PlanOnce", server.channel.unary_unary), ("Plan", server.channel.unary_stream)]:
        rpc = call(f"/cvp.planner.v1.Planner/{method}", request_serializer=None, response_deserializer=None)
        with pytest.raises(grpc.RpcError) as e:
            r = rpc(body, timeout=30)
            if method == "Plan":
                list(r)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (method, e.value)
        assert "malformed protobuf" in e.value.details(), e.value.details()
    assert server.stub.GetModelInfo(server.pb.GetModelInfoRequest(), timeout=30).bundle_hash
