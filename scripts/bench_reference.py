"""Times the Python reference sampler (training/cvp_train/reference.py) on one request, for
docs/benchmarks.md: latency of one plan, and the wall time of N plans back to back (it has no
batching, so 'concurrency N' is N sequential plans). With --start/--goal images a plan loads and
encodes them first, as the server does for an image request. Prints JSON; with --serve it
instead plans once per line read from stdin and prints each plan's seconds (cvp-bench --grpc
interleaves it with in-process and gRPC plans)."""
import argparse
import json
import sys
import time
from pathlib import Path

root = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(root / "training"))
import numpy as np  # noqa: E402
import torch  # noqa: E402
from cvp_train import reference as ref  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--bundle", required=True)
ap.add_argument("--factors", type=int, default=3)
ap.add_argument("--steps", type=int, default=50)
ap.add_argument("--repeats", type=int, default=3)
ap.add_argument("--concurrency", type=int, default=8, help="0: latency only")
ap.add_argument("--threads", type=int, default=2)
ap.add_argument("--start", help="start image (PNG/JPEG); with --goal")
ap.add_argument("--goal", help="goal image")
ap.add_argument("--serve", action="store_true",
                help="after warm-up print 'ready', then run one plan per line read, printing its seconds")
a = ap.parse_args()
torch.set_num_threads(a.threads)
# The baseline is plain PyTorch at its fastest, not the replay form the parity tests need: the
# TorchScript executor's optimisation back on (reference.py turns it off for bit-parity) and the
# denoisers on the request's own factors (no replay blocks).
torch._C._set_graph_executor_optimize(True)
b = ref.Bundle(a.bundle)
shape = list(b.latent_shape)
opts = ref.Options("compositional", "sync_async", a.factors, a.steps, 0.6, 0.6, 1, replay_block_factors=0)


def plan():
    if a.start:
        with torch.no_grad():
            lat = b.encode_images(np.stack([b.load_image(a.start), b.load_image(a.goal)]))
        s, g = lat[0], lat[1]
    else:
        s, g = torch.full(shape, -0.5), torch.full(shape, 0.5)
    out = ref.sample(b, s, g, opts)
    b.actions(out.plan)


plan()  # warm-up
if a.serve:
    print("ready", flush=True)
    for _ in sys.stdin:
        t0 = time.perf_counter()
        plan()
        print(time.perf_counter() - t0, flush=True)
    sys.exit(0)
lat = []
for _ in range(a.repeats):
    t0 = time.perf_counter()
    plan()
    lat.append(time.perf_counter() - t0)
lat.sort()
t0 = time.perf_counter()
for _ in range(a.concurrency):
    plan()
wall = time.perf_counter() - t0
print(json.dumps({"latency_p50_seconds": lat[len(lat) // 2], "sequential_wall_seconds": wall,
                  "throughput_plans_per_s": a.concurrency / wall if a.concurrency else None,
                  "threads": a.threads}))
