"""Reproduce the demo bundle: data -> tokenizer -> clip DiT -> inverse dynamics -> TorchScript bundle.

    python -m cvp_train.build_bundle --out ../bundles/demo            # full bundle (~25 min, 2 cores)
    python -m cvp_train.build_bundle --smoke --out /tmp/cvp-smoke      # CI smoke (< 2 min)

Everything is seeded (data seed, training seed); with the same torch version and thread count
the exported files are byte-identical (TorchScript zips are rewritten with fixed timestamps).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np
import torch

from . import data, export, train, world


def verify_bundle(bundle_dir: str, batch_sizes=(1, 2, 5)) -> dict:
    """Load every TorchScript file of a bundle and run it with several batch sizes."""
    import tomllib

    with open(os.path.join(bundle_dir, "bundle.toml"), "rb") as f:
        m = tomllib.load(f)
    tok, den, idm_m = m["tokenizer"], m["denoiser"], m["inverse_dynamics"]
    enc = torch.jit.load(os.path.join(bundle_dir, tok["encoder"]))
    dec = torch.jit.load(os.path.join(bundle_dir, tok["decoder"]))
    ema = torch.jit.load(os.path.join(bundle_dir, den["ema"]))
    online = torch.jit.load(os.path.join(bundle_dir, den["online"]))
    idm = torch.jit.load(os.path.join(bundle_dir, idm_m["model"]))
    H, W = int(tok["input_height"]), int(tok["input_width"])
    C, h, w = den["latent_shape"]
    T = int(den["clip_frames"])
    A = len(idm_m["action_min"])
    g = torch.Generator().manual_seed(0)
    for B in batch_sizes:
        x = torch.rand(B, 3, H, W, generator=g) * 2 - 1
        z = enc(x)
        assert isinstance(z, tuple) and tuple(z[0].shape) == (B, C, h, w), f"encoder shape {z[0].shape}"
        y = dec(z[0])
        assert tuple(y.shape) == (B, 3, H, W) and float(y.detach().abs().max()) <= 1.0
        # batched == per-sample
        y1 = dec(z[0][:1])
        assert torch.allclose(y[:1], y1, atol=1e-5)
        for TT in sorted({T, 2}):
            xt = torch.randn(B, TT, C, h, w, generator=g, requires_grad=True)
            t = torch.randint(0, 500, (B,), generator=g)
            x0 = ema(xt, t)
            assert tuple(x0.shape) == (B, TT, C, h, w)
            (gr,) = torch.autograd.grad(x0.square().sum(), xt)
            assert torch.isfinite(gr).all()
            with torch.no_grad():
                x0o = online(xt, t)
                assert tuple(x0o.shape) == (B, TT, C, h, w)
                assert torch.allclose(ema(xt[:1], t[:1]), x0[:1], atol=1e-4)
        za, zb = torch.randn(B, C, h, w, generator=g), torch.randn(B, C, h, w, generator=g)
        a = idm(za, zb)
        assert tuple(a.shape) == (B, A) and float(a.detach().abs().max()) <= 1.0
    return {"ok": True, "batch_sizes": list(batch_sizes)}


def write_examples(bundle_dir: str, out_dir: str, start_idx: int = 0, goal_idx: int = 2) -> dict:
    """Example OOD task (start_0 -> goal_2): PNGs at the tokenizer input size plus their latents."""
    from PIL import Image

    from .reference import Bundle, tensor_to_json

    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(2024)
    sp, gp = world.sample_task(rng, start_idx, goal_idx)
    s_img = world.render(world.initial_state(sp))
    g_img = world.render(world.goal_state(gp))
    Image.fromarray(s_img).save(os.path.join(out_dir, "start.png"))
    Image.fromarray(g_img).save(os.path.join(out_dir, "goal.png"))
    b = Bundle(bundle_dir)
    lat = b.encode_images(np.stack([s_img, g_img]))
    for name, z in (("start", lat[0]), ("goal", lat[1])):
        with open(os.path.join(out_dir, f"{name}_latent.json"), "w") as f:
            json.dump(tensor_to_json(z), f)
    meta = {
        "task": f"start_{start_idx} -> goal_{goal_idx} (OOD: no demonstration pairs these)",
        "start_pose": [float(v) for v in sp],
        "goal_pose": [float(v) for v in gp],
    }
    with open(os.path.join(out_dir, "task.json"), "w") as f:
        json.dump(meta, f, indent=2)
    return meta


def build(out_dir: str, smoke: bool, threads: int, quiet: bool = False, examples_dir: str | None = None,
          approach_fraction: float | None = None, recovery_fraction: float | None = None,
          grasp_offset_fraction: float | None = None) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    log = train.Logger(quiet)
    cfg = train.smoke_config() if smoke else train.TrainConfig()
    times = {}
    t = time.time()
    if approach_fraction is not None:
        cfg.approach_fraction = approach_fraction
    if recovery_fraction is not None:
        cfg.recovery_fraction = recovery_fraction
    if grasp_offset_fraction is not None:
        cfg.grasp_offset_fraction = grasp_offset_fraction
    demo_cfg = world.DemoConfig(cfg.speed_min, cfg.speed_max, approach_fraction=cfg.approach_fraction,
                                approach_radius=cfg.approach_radius, recovery_fraction=cfg.recovery_fraction,
                                grasp_offset_fraction=cfg.grasp_offset_fraction, grasp_offset_sigma=cfg.grasp_offset_sigma)
    ds = data.generate(cfg.demos_per_pair, cfg.data_seed, demo_cfg)
    times["data_s"] = time.time() - t
    log(f"data: {ds.num_demos} demos, {len(ds.frames)} frames (IND pairs only)")
    t = time.time()
    enc, dec, tok_info = train.train_tokenizer(ds, cfg, log)
    times["tokenizer_s"] = time.time() - t
    t = time.time()
    lat = train.encode(enc, ds.frames, cfg.latent_scale)
    log(f"latents: {tuple(lat.shape)} std {lat.std().item():.3f}")
    online, ema, dit_info = train.train_dit(lat, ds, cfg, log)
    times["dit_s"] = time.time() - t
    t = time.time()
    idm, idm_info = train.train_idm(lat, ds, cfg, log)
    times["idm_s"] = time.time() - t
    info = {f"tokenizer_{k}": v for k, v in tok_info.items()}
    info.update({f"dit_{k}": v for k, v in dit_info.items()})
    info.update({f"idm_{k}": v for k, v in idm_info.items()})
    if os.path.isdir(out_dir):
        for sub in ("tokenizer", "denoiser"):
            shutil.rmtree(os.path.join(out_dir, sub), ignore_errors=True)
    os.makedirs(out_dir, exist_ok=True)
    hashes = export.write_bundle(out_dir, enc, dec, online, ema, idm, cfg, info, safety=export.demo_safety_table())
    verify = verify_bundle(out_dir)
    size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(out_dir) for f in fs)
    summary = {
        "out": out_dir,
        "smoke": smoke,
        "threads": threads,
        "frames": int(len(ds.frames)),
        "demos": int(ds.num_demos),
        "times_s": {k: round(v, 1) for k, v in times.items()},
        "total_s": round(sum(times.values()), 1),
        "bundle_bytes": size,
        "bundle_hash": export.bundle_hash(out_dir),
        "sha256": hashes,
        "metrics": info,
        "verify": verify,
    }
    if examples_dir:
        summary["examples"] = write_examples(out_dir, examples_dir)
    log("done: " + json.dumps({k: summary[k] for k in ("total_s", "bundle_bytes", "bundle_hash")}))
    return summary


def main(argv=None) -> int:
    # TorchScript serialises some attribute sets in hash order: pin the hash seed so that the
    # exported files are byte-identical across runs (re-exec once with PYTHONHASHSEED=0).
    if os.environ.get("PYTHONHASHSEED") != "0" and argv is None:
        env = dict(os.environ, PYTHONHASHSEED="0")
        os.execve(sys.executable, [sys.executable, "-m", "cvp_train.build_bundle"] + sys.argv[1:], env)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="bundle directory (default: ../bundles/demo, smoke: a temp dir)")
    ap.add_argument("--smoke", action="store_true", help="a few steps of each model on tiny data (CI)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--examples", default=None, help="also write example start/goal PNGs here (e.g. ../examples)")
    ap.add_argument("--summary", default=None, help="write the JSON summary here")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--approach-fraction", type=float, default=None,
                    help="fraction of demos whose gripper starts away from the cube (TrainConfig.approach_fraction; default 0)")
    ap.add_argument("--recovery-fraction", type=float, default=None,
                    help="fraction of demos whose gripper starts closed and empty on its way to the hub (TrainConfig.recovery_fraction; default 0)")
    ap.add_argument("--grasp-offset-fraction", type=float, default=None,
                    help="fraction of demos that grasp the cube off its centre (TrainConfig.grasp_offset_fraction; default 0)")
    a = ap.parse_args(argv)
    out = a.out
    if out is None:
        out = tempfile.mkdtemp(prefix="cvp-smoke-") if a.smoke else os.path.join(os.path.dirname(__file__), "..", "..", "bundles", "demo")
    summary = build(os.path.abspath(out), a.smoke, a.threads, a.quiet, a.examples, a.approach_fraction, a.recovery_fraction,
                    a.grasp_offset_fraction)
    js = json.dumps(summary, indent=2)
    if a.summary:
        with open(a.summary, "w") as f:
            f.write(js + "\n")
    print(js)
    return 0


if __name__ == "__main__":
    sys.exit(main())
