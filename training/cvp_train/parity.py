"""Parity check: the running cvp-server vs the Python reference sampler on the same bundle.

    python -m cvp_train.parity --server 127.0.0.1:50051 --bundle ../bundles/demo \
        --start ../examples/start_latent.json --goal ../examples/goal_latent.json --steps 20

Sends the start/goal as latent tensors (bypassing the tokenizer), runs every method with the same
seed in both, and fails (exit 1) when the relative difference ||server - ref|| / ||ref|| of the
merged latent plan exceeds --tol (default 1e-4).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from . import reference as ref
from .benchmark import METHOD_SPECS, GrpcBackend, action_array


def compare(be: GrpcBackend, b: ref.Bundle, s: torch.Tensor, g: torch.Tensor, methods, factors: int, steps: int,
            guidance_weight: float = 0.6, discount: float = 0.6, seed: int = 7, images=None) -> list[dict]:
    """Run each method in the server and in the reference; returns one report per method.

    With ``images=(start_png, goal_png)`` the server gets the encoded images (its decoder and
    tokenizer path) and the reference encodes the same PNGs; otherwise both get the latents.
    """
    pb = be.pb
    if images is not None:
        lat = b.encode_images(np.stack([b.load_image(images[0]), b.load_image(images[1])]))
        s, g = lat[0], lat[1]

    def obs(t, png):
        if png is not None:
            return pb.Observation(encoded_image=png)
        return pb.Observation(latent=pb.Tensor(shape=list(t.shape), data=t.reshape(-1).tolist()))

    report = []
    for name in methods:
        method, mp = METHOD_SPECS[name]
        out = ref.sample(b, s, g, ref.Options(method, mp, factors, steps, guidance_weight, discount, seed))
        m = {"compositional": pb.METHOD_COMPOSITIONAL, "diffcollage": pb.METHOD_DIFFCOLLAGE, "unguided": pb.METHOD_UNGUIDED}[method]
        p = {"sync_async": pb.MESSAGE_PASSING_SYNC_ASYNC, "sync": pb.MESSAGE_PASSING_SYNC, "async": pb.MESSAGE_PASSING_ASYNC}[mp]
        opts = pb.PlanOptions(method=m, message_passing=p, factors=factors, sampling_steps=steps,
                              guidance_weight=guidance_weight, discount=discount, seed=seed)
        req = pb.PlanRequest(start=obs(s, images[0] if images else None), goal=obs(g, images[1] if images else None), options=opts)
        res = be.stub.PlanOnce(req, timeout=600)
        srv = np.asarray(res.latent_plan.data, np.float32).reshape(list(res.latent_plan.shape))
        r = out.plan.numpy()
        rel = float(np.linalg.norm(srv - r) / max(float(np.linalg.norm(r)), 1e-12))
        acts_ref = b.actions(out.plan)
        acts_srv = action_array(res)
        report.append({
            "method": name, "factors": factors, "steps": steps, "seed": seed, "images": images is not None,
            "relative_difference": rel,
            "actions_max_abs_difference": float(np.abs(acts_ref - acts_srv).max()) if acts_srv.shape == acts_ref.shape else float("inf"),
            "server_boundary_residual": float(res.stats.boundary_residual),
            "reference_boundary_residual": out.boundary_residual,
        })
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", required=True)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--start", required=True, help="latent .npy/.json or image")
    ap.add_argument("--goal", required=True)
    ap.add_argument("--methods", nargs="+", default=list(METHOD_SPECS), choices=list(METHOD_SPECS))
    ap.add_argument("--factors", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--guidance-weight", type=float, default=0.6)
    ap.add_argument("--discount", type=float, default=0.6)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--send-images", action="store_true", help="send PNG bytes (start/goal must be images)")
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads for the reference; use the server's --threads (default: torch's "
                         "default, as cvp-server without --threads). The tokenizer encoder's convolutions "
                         "round differently with the thread count, so with --send-images the two must match.")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    b = ref.Bundle(a.bundle)
    be = GrpcBackend(a.server)
    images = None
    if a.send_images:
        images = (open(a.start, "rb").read(), open(a.goal, "rb").read())
        s = g = None
    else:
        s = ref.load_latent_or_image(b, a.start)
        g = ref.load_latent_or_image(b, a.goal)
    report = compare(be, b, s, g, a.methods, a.factors, a.steps, a.guidance_weight, a.discount, a.seed, images)
    for r in report:
        print(json.dumps(r))
    worst = max(r["relative_difference"] for r in report)
    ok = worst <= a.tol
    print(f"parity {'OK' if ok else 'FAILED'}: worst relative difference {worst:.3e} (tol {a.tol:g})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
