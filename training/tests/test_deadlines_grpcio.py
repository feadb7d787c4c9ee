"""Client deadlines from a grpcio client (issue 15): a grpcio `timeout` sets `grpc-timeout` and
also cancels the call (RST_STREAM) when its own timer fires, which can reach the server a little
before the server's reading of the deadline. Either way the call ends DEADLINE_EXCEEDED, it is
counted as `deadline_exceeded` (never `cancelled`) in cvp_requests_total, and the server goes on.
"""

import re
import time
import urllib.request

import grpc
import numpy as np
import pytest

from conftest import free_port, running_server
from cvp_train import reference as ref


def counts(metrics_port):
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10).read().decode()
    out = {}
    for line in text.splitlines():
        m = re.match(r'cvp_requests_total\{([^}]*)\} (\S+)', line)
        if m:
            labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
            out[labels.get("outcome")] = out.get(labels.get("outcome"), 0) + float(m.group(2))
    return out  # by outcome, summed over the planning methods


def test_grpcio_timeouts_are_deadline_exceeded_and_counted_so(tiny_bundle):
    metrics_port = free_port()
    with running_server(tiny_bundle, "--metrics-listen", f"127.0.0.1:{metrics_port}", "--threads", "1") as server:
        pb = server.pb
        b = ref.Bundle(tiny_bundle)
        n = int(np.prod(b.latent_shape))

        def request(factors, steps):
            latent = lambda v: pb.Observation(latent=pb.Tensor(shape=list(b.latent_shape), data=[v] * n))  # noqa: E731
            return pb.PlanRequest(start=latent(-0.5), goal=latent(0.5),
                                  options=pb.PlanOptions(factors=factors, sampling_steps=steps, seed=1, progress_every=1))

        # How long the long plan takes here; the deadlines below are a fraction of it.
        t0 = time.perf_counter()
        server.stub.PlanOnce(request(8, 500), timeout=600)
        full_s = time.perf_counter() - t0
        timeout_s = max(0.2, min(2.0, full_s / 4))
        if full_s < 0.4:
            pytest.skip(f"the longest plan takes {full_s:.2f} s here, too short to cut")

        for rpc in ("PlanOnce", "Plan"):
            for _ in range(3):
                t0 = time.perf_counter()
                with pytest.raises(grpc.RpcError) as e:
                    if rpc == "PlanOnce":
                        server.stub.PlanOnce(request(8, 500), timeout=timeout_s)
                    else:
                        list(server.stub.Plan(request(8, 500), timeout=timeout_s))
                assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED, (rpc, e.value)
                assert time.perf_counter() - t0 < timeout_s + 2.0
        # the outcome is recorded when the call's guard drops, just after the client saw it end
        deadline = time.time() + 10
        while time.time() < deadline:
            c = counts(metrics_port)
            if c.get("deadline_exceeded", 0) >= 6:
                break
            time.sleep(0.1)
        assert c.get("deadline_exceeded", 0) == 6, c
        assert c.get("cancelled", 0) == 0, c
        assert c.get("ok", 0) == 1, c
        # and the server still plans
        r = server.stub.PlanOnce(request(2, 3), timeout=60)
        assert len(r.actions) == 2 * (b.clip_frames - 1)
