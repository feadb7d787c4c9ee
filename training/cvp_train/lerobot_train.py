"""Train a bundle from a LeRobot v3.0 dataset, and export it (docs/training.md).

    python -m cvp_train.lerobot_train train --dataset PATH --camera KEY --pose-mapping FILE --out bundles/NAME
    python -m cvp_train.lerobot_train export --out bundles/NAME [--checkpoints bundles/NAME.ckpt]

`train` reads the dataset (cvp_train.lerobot: one camera stream, the pose mapping, resampled to the
bundle's control rate), then trains the tokenizer (or takes a Cosmos-interface tokenizer with
--tokenizer DIR), the clip denoiser (online + EMA) and the inverse dynamics with the loops of
cvp_train.train, checkpointing every --checkpoint-every steps into --checkpoints (default
OUT.ckpt); --resume continues from there. At the end it exports the bundle to --out (what
`export` does from the checkpoints alone) and checks it with build_bundle.verify_bundle.
Sizes: --preset small (default, CPU), demo (the demo bundle's config), paper / paper-large (the
paper's shapes, for a GPU); every TrainConfig field can be overridden (--dit-width 256 ...).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time

import numpy as np
import torch

from . import export, train
from .train import TrainConfig

# Fields of TrainConfig that belong to the demo world's data generator, or are derived: a LeRobot
# dataset brings its own demonstrations.
_NOT_OPTIONS = {"data_seed", "demos_per_pair", "speed_min", "speed_max", "latent_hw", "approach_fraction", "approach_radius",
                "recovery_fraction", "grasp_offset_fraction", "grasp_offset_sigma"}

PRESETS = {
    # small: minutes on a 2-core CPU
    "small": dict(tok_width=32, tok_steps=600, tok_batch=32, dit_width=64, dit_depth=2, dit_heads=2, dit_steps=1500, dit_batch=64, dit_warmup=100, idm_hidden=128, idm_steps=800, idm_batch=128),
    # demo: exactly the demo bundle's config (cvp_train.train.TrainConfig defaults)
    "demo": dict(),
    # the paper's shapes (NOTES: 256x256 frames, 16x16x16 latents, clips of 16, DiT 12 blocks x 768)
    "paper": dict(image_size=256, latent_channels=16, clip_frames=16, tok_width=128, tok_steps=20000, tok_batch=32, dit_width=768, dit_depth=12, dit_heads=12, dit_steps=100000, dit_batch=128, dit_lr=1e-4, dit_warmup=2000, ema_decay=0.9999, idm_hidden=1024, idm_steps=20000, idm_batch=256),
    # the paper's largest DiT (24 blocks x 1024)
    "paper-large": dict(image_size=256, latent_channels=16, clip_frames=16, tok_width=128, tok_steps=20000, tok_batch=32, dit_width=1024, dit_depth=24, dit_heads=16, dit_steps=200000, dit_batch=128, dit_lr=1e-4, dit_warmup=2000, ema_decay=0.9999, idm_hidden=1024, idm_steps=20000, idm_batch=256),
}
EXIT_STOPPED = 3  # --max-steps reached: checkpoints written, run again with --resume


def _opt_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def build_config(a: argparse.Namespace) -> TrainConfig:
    cfg = TrainConfig(**PRESETS[a.preset])
    for f in dataclasses.fields(TrainConfig):
        if f.name in _NOT_OPTIONS:
            continue
        v = getattr(a, f.name, None)
        if v is not None:
            setattr(cfg, f.name, type(getattr(cfg, f.name))(v))
    if cfg.image_size % 16:
        raise SystemExit(f"error: --image-size {cfg.image_size} is not a multiple of 16 (the tokenizer's compression)")
    cfg.latent_hw = cfg.image_size // 16
    if cfg.dit_width % cfg.dit_heads or cfg.dit_width % 2:
        raise SystemExit(f"error: --dit-width {cfg.dit_width} must be even and a multiple of --dit-heads {cfg.dit_heads}")
    if cfg.clip_frames < 2:
        raise SystemExit("error: --clip-frames must be >= 2")
    return cfg


def external_tokenizer(path: str, image_size: int, device: str):
    """Load a Cosmos-interface tokenizer (DIR/encoder.jit, DIR/decoder.jit) and probe its latent shape."""
    files = (os.path.join(path, "encoder.jit"), os.path.join(path, "decoder.jit"))
    for f in files:
        if not os.path.exists(f):
            raise SystemExit(f"error: --tokenizer {path}: {os.path.basename(f)} not found (expected encoder.jit and decoder.jit, the Cosmos TorchScript interface)")
    enc = torch.jit.load(files[0], map_location=device).eval()
    dec = torch.jit.load(files[1], map_location=device).eval()
    with torch.no_grad():
        z = enc(torch.zeros(1, 3, image_size, image_size, device=device))
        if not isinstance(z, (tuple, list)):
            z = (z,)
        shape = tuple(z[0].shape[1:])
        y = dec(z[0])
    if len(shape) != 3 or shape[1] != shape[2]:
        raise SystemExit(f"error: --tokenizer {path}: encoder latent {shape} is not [C, h, h]")
    if tuple(y.shape) != (1, 3, image_size, image_size):
        raise SystemExit(f"error: --tokenizer {path}: decoder output {tuple(y.shape)} != (1, 3, {image_size}, {image_size})")

    class Wrapped(torch.nn.Module):  # encode() indexes [0] of the tuple; accept bare tensors too
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            r = self.m(x)
            return r if isinstance(r, (tuple, list)) else (r,)

    return Wrapped(enc), dec, files, shape


def _paths(out: str, checkpoints: str | None) -> tuple[str, str]:
    out = os.path.abspath(out)
    return out, os.path.abspath(checkpoints or (out.rstrip("/") + ".ckpt"))


def _save_final(ckpt: str, stage: str, state: dict) -> None:
    tmp = os.path.join(ckpt, f"{stage}.final.pt.tmp")
    torch.save(state, tmp)
    os.replace(tmp, os.path.join(ckpt, f"{stage}.final.pt"))


def _load_final(ckpt: str, stage: str) -> dict | None:
    p = os.path.join(ckpt, f"{stage}.final.pt")
    return torch.load(p, map_location="cpu", weights_only=False) if os.path.exists(p) else None


def cmd_train(a: argparse.Namespace) -> int:
    from . import lerobot

    torch.set_num_threads(a.threads)
    if a.device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SystemExit(f"error: --device {a.device}: CUDA is not available to this torch ({torch.__version__})")
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    elif a.device != "cpu":
        raise SystemExit(f"error: --device {a.device}: use cpu, cuda or cuda:N")
    out, ckpt = _paths(a.out, a.checkpoints)
    cfg = build_config(a)
    log = train.Logger(a.quiet)
    progress = {"on": True, "off": False, "auto": sys.stderr.isatty()}[a.progress]
    log.tqdm = progress
    ext = None
    if a.tokenizer:
        enc_ext, dec_ext, tok_files, shape = external_tokenizer(a.tokenizer, cfg.image_size, a.device)
        cfg.latent_channels, cfg.latent_hw = int(shape[0]), int(shape[1])
        ext = os.path.abspath(a.tokenizer)
    # the data (resampled to the control rate, at the tokenizer's input size)
    t = time.time()
    rd_fps = lerobot.Reader(a.dataset).fps
    rate = float(a.control_rate or rd_fps)
    td = lerobot.load_training_data(a.dataset, a.camera, a.pose_mapping, cfg.image_size, rate, cfg.clip_frames, a.max_episodes, log, progress)
    ds = td.dataset
    times = {"data_s": time.time() - t}
    log(f"data: {ds.num_demos} episodes, {len(ds.frames)} frames at {rate:g} Hz from {a.dataset} ({td.summary['episodes_dropped']} dropped)")
    run_meta = {
        "config": dataclasses.asdict(cfg),
        "name": a.name or os.path.basename(out.rstrip("/")),
        "default_sampling_steps": int(a.default_sampling_steps),
        "action_min": td.action_min,
        "action_max": td.action_max,
        "control_rate_hz": rate,
        "probe_names": td.probe_names,
        "data": td.summary,
        "tokenizer": ext,
    }
    run_json = os.path.join(ckpt, "run.json")
    if os.path.exists(run_json):
        if not a.resume:
            raise SystemExit(f"error: {ckpt} holds checkpoints of an earlier run: pass --resume to continue it, or remove the directory")
        with open(run_json) as f:
            old = json.load(f)
        diff = [k for k in ("config", "action_min", "action_max", "control_rate_hz", "tokenizer") if old.get(k) != run_meta[k]]
        diff += [f"data.{k}" for k in ("dataset", "camera", "pose_mapping", "frames") if old["data"].get(k) != td.summary.get(k)]
        if diff:
            raise SystemExit(f"error: --resume: this run differs from the one in {run_json} in: {', '.join(diff)}")
        log(f"resuming from {ckpt}")
    else:
        os.makedirs(ckpt, exist_ok=True)
        with open(run_json, "w") as f:
            json.dump(run_meta, f, indent=2)
    run = train.Run(device=a.device, ckpt_dir=ckpt, ckpt_every=a.checkpoint_every, progress=progress, max_steps=a.max_steps)
    try:
        # tokenizer
        t = time.time()
        fin = _load_final(ckpt, "tokenizer")
        if ext:
            tok_dir = os.path.join(ckpt, "tokenizer")
            os.makedirs(tok_dir, exist_ok=True)
            for f in tok_files:
                shutil.copyfile(f, os.path.join(tok_dir, os.path.basename(f)))
            enc = enc_ext
            tok_info = {}
        elif fin is not None:
            enc, dec = train.make_tokenizer(cfg)
            enc.load_state_dict(fin["enc"])
            dec.load_state_dict(fin["dec"])
            enc.eval(), dec.eval()
            tok_info = fin["info"]
            log("tokenizer: done in an earlier run (checkpoint)")
        else:
            probe = train.standardise_probe(ds.states)
            enc, dec, tok_info = train.train_tokenizer(ds, cfg, log, probe, td.background, run)
            _save_final(ckpt, "tokenizer", {"enc": train._cpu_state(enc), "dec": train._cpu_state(dec), "info": tok_info})
        times["tokenizer_s"] = time.time() - t
        t = time.time()
        lat = train.encode(enc.to(a.device), ds.frames, cfg.latent_scale, device=a.device).cpu()
        if ext:
            tok_info = {"latent_std": float(lat.std())}
            _save_final(ckpt, "tokenizer", {"external": True, "info": tok_info})
        log(f"latents: {tuple(lat.shape)} std {lat.std().item():.3f}")
        # clip denoiser
        fin = _load_final(ckpt, "dit")
        if fin is not None:
            dit_info = fin["info"]
            log("dit: done in an earlier run (checkpoint)")
        else:
            online, ema, dit_info = train.train_dit(lat, ds, cfg, log, run)
            _save_final(ckpt, "dit", {"online": train._cpu_state(online), "ema": train._cpu_state(ema), "info": dit_info})
        times["dit_s"] = time.time() - t
        # inverse dynamics
        t = time.time()
        fin = _load_final(ckpt, "idm")
        if fin is not None:
            log("idm: done in an earlier run (checkpoint)")
        else:
            idm, idm_info = train.train_idm(lat, ds, cfg, log, td.action_min, td.action_max, run)
            _save_final(ckpt, "idm", {"idm": train._cpu_state(idm), "info": idm_info})
        times["idm_s"] = time.time() - t
    except train.StopTraining as e:
        log(f"{e}; checkpoints in {ckpt}: run the same command with --resume to continue")
        return EXIT_STOPPED
    summary = {"checkpoints": ckpt, "times_s": {k: round(v, 1) for k, v in times.items()}, "data": td.summary}
    if not a.no_export:
        summary.update(export_bundle(out, ckpt, a.name))
    log("done: " + json.dumps({k: summary[k] for k in ("times_s",) if k in summary} | {"bundle": summary.get("out")}))
    print(json.dumps(summary, indent=2))
    return 0


def export_bundle(out: str, ckpt: str, name: str | None = None) -> dict:
    """Write the bundle from the final checkpoints of a run (no dataset needed) and verify it."""
    from .build_bundle import verify_bundle

    run_json = os.path.join(ckpt, "run.json")
    if not os.path.exists(run_json):
        raise SystemExit(f"error: {run_json} not found: train first (python -m cvp_train.lerobot_train train ... --checkpoints {ckpt})")
    with open(run_json) as f:
        meta = json.load(f)
    cfg = TrainConfig(**meta["config"])
    fins = {s: _load_final(ckpt, s) for s in ("tokenizer", "dit", "idm")}
    missing = [s for s, v in fins.items() if v is None]
    if missing:
        raise SystemExit(f"error: {ckpt}: stage(s) not finished: {', '.join(missing)} (continue with train ... --resume)")
    tok_files = None
    enc = dec = None
    if meta.get("tokenizer"):
        tok_files = (os.path.join(ckpt, "tokenizer", "encoder.jit"), os.path.join(ckpt, "tokenizer", "decoder.jit"))
    else:
        enc, dec = train.make_tokenizer(cfg)
        enc.load_state_dict(fins["tokenizer"]["enc"])
        dec.load_state_dict(fins["tokenizer"]["dec"])
    online, ema = train.make_dit(cfg), train.make_dit(cfg)
    online.load_state_dict(fins["dit"]["online"])
    ema.load_state_dict(fins["dit"]["ema"])
    idm = train.make_idm(cfg, len(meta["action_min"]))
    idm.load_state_dict(fins["idm"]["idm"])
    for m in (enc, dec, online, ema, idm):
        if m is not None:
            m.eval()
    info = {f"tokenizer_{k}": v for k, v in fins["tokenizer"]["info"].items()}
    info.update({f"dit_{k}": v for k, v in fins["dit"]["info"].items()})
    info.update({f"idm_{k}": v for k, v in fins["idm"]["info"].items()})
    d = meta["data"]
    provenance = {
        "lerobot": {
            "dataset": d["dataset"],
            "codebase_version": str(d.get("codebase_version")),
            "robot_type": d.get("robot_type") or "",
            "fps": float(d["fps"]),
            "camera": d["camera"],
            "pose_mapping": d["pose_mapping"],
            "source": d["source"],
            "source_kind": d["source_kind"],
            "orientation": d["orientation"],
            "probe_features": list(d["probe_features"]),
            "episodes_used": int(d["episodes_used"]),
            "episodes_dropped": int(d["episodes_dropped"]),
            "frames": int(d["frames"]),
            "tokenizer": meta.get("tokenizer") or "trained (cvp_train.models.Encoder/Decoder)",
        }
    }
    if os.path.isdir(out):
        for sub in ("tokenizer", "denoiser"):
            shutil.rmtree(os.path.join(out, sub), ignore_errors=True)
    os.makedirs(out, exist_ok=True)
    bname = name or meta["name"]
    hashes = export.write_bundle(
        out, enc, dec, online, ema, idm, cfg, info, name=bname, default_steps=meta["default_sampling_steps"],
        tokenizer_files=tok_files, action_min=meta["action_min"], action_max=meta["action_max"],
        control_rate_hz=meta["control_rate_hz"], producer="python -m cvp_train.lerobot_train (training/)", provenance=provenance,
        config={k: v for k, v in export.config_table(cfg).items() if k not in _NOT_OPTIONS or k == "latent_hw"},
    )
    verify = verify_bundle(out)
    size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(out) for f in fs)
    return {"out": out, "name": bname, "bundle_bytes": size, "bundle_hash": export.bundle_hash(out), "sha256": hashes, "metrics": info, "verify": verify}


def cmd_export(a: argparse.Namespace) -> int:
    out, ckpt = _paths(a.out, a.checkpoints)
    print(json.dumps(export_bundle(out, ckpt, a.name), indent=2))
    return 0


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m cvp_train.lerobot_train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train tokenizer, clip denoiser and inverse dynamics from a LeRobot v3.0 dataset, then export", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = t.add_argument_group("data")
    g.add_argument("--dataset", required=True, help="LeRobot v3.0 dataset directory (meta/info.json, meta/episodes, data, videos)")
    g.add_argument("--camera", required=True, help="camera feature key, e.g. observation.images.top")
    g.add_argument("--pose-mapping", required=True, help="TOML/JSON file mapping dataset columns to x,y,z,qx,qy,qz,qw,gripper (docs/training.md)")
    g.add_argument("--control-rate", type=float, default=None, help="bundle control rate in Hz (frames are resampled to it; default: the dataset's fps)")
    g.add_argument("--max-episodes", type=int, default=None, help="use only the first N episodes")
    g = t.add_argument_group("output and run")
    g.add_argument("--out", required=True, help="bundle directory to export to (cvp-server --bundle OUT)")
    g.add_argument("--name", default=None, help="bundle name in bundle.toml (default: the basename of --out)")
    g.add_argument("--checkpoints", default=None, help="checkpoint directory (default: OUT.ckpt)")
    g.add_argument("--checkpoint-every", type=int, default=500, help="save a checkpoint every N optimizer steps of a stage (and at its end)")
    g.add_argument("--resume", action="store_true", help="continue the run whose checkpoints are in --checkpoints")
    g.add_argument("--max-steps", type=int, default=None, help=f"take at most N optimizer steps in this invocation, then checkpoint and exit {EXIT_STOPPED}")
    g.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    g.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    g.add_argument("--progress", choices=["auto", "on", "off"], default="auto", help="tqdm progress bars (auto: when stderr is a terminal)")
    g.add_argument("--no-export", action="store_true", help="train only (export later with the export command)")
    g.add_argument("--default-sampling-steps", type=int, default=100, help="the bundle's default_sampling_steps")
    g.add_argument("--tokenizer", default=None, help="directory with a Cosmos-interface tokenizer (encoder.jit, decoder.jit) to use instead of training one")
    g.add_argument("--quiet", action="store_true", help="no log lines")
    g = t.add_argument_group("model sizes and steps (a preset, then any TrainConfig field)")
    g.add_argument("--preset", choices=list(PRESETS), default="small", help="small: CPU minutes; demo: the demo bundle's config; paper / paper-large: the paper's shapes (GPU)")
    defaults = TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        if f.name in _NOT_OPTIONS:
            continue
        d = getattr(defaults, f.name)
        g.add_argument(_opt_name(f.name), dest=f.name, type=type(d), default=argparse.SUPPRESS, help=f"TrainConfig.{f.name} (default: the preset's; demo preset {d})")
    e = sub.add_parser("export", help="write the bundle from a run's final checkpoints", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    e.add_argument("--out", required=True, help="bundle directory")
    e.add_argument("--checkpoints", default=None, help="checkpoint directory of the run (default: OUT.ckpt)")
    e.add_argument("--name", default=None, help="bundle name (default: the run's)")
    return ap


def main(argv=None) -> int:
    # TorchScript serialises some attribute sets in hash order: pin the hash seed so that exports
    # are byte-identical across runs (as cvp_train.build_bundle does).
    if os.environ.get("PYTHONHASHSEED") != "0" and argv is None:
        env = dict(os.environ, PYTHONHASHSEED="0")
        os.execve(sys.executable, [sys.executable, "-m", "cvp_train.lerobot_train"] + sys.argv[1:], env)
    a = parser().parse_args(argv)
    from .lerobot import DatasetError

    try:
        return cmd_train(a) if a.cmd == "train" else cmd_export(a)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
