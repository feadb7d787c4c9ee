"""Training loops for the tokenizer, the clip DiT and the inverse-dynamics model (seeded).

Shared by the demo bundle (cvp_train.build_bundle: the demo world's data, CPU, no hooks) and the
LeRobot CLI (cvp_train.lerobot_train: any dataset, ``--device``, progress bars, checkpoints). The
optional :class:`Run` carries those run-time hooks; without one (or with ``Run()``) the loops do
exactly what they did for the demo bundle, so its files stay byte-identical.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import world
from .data import Dataset, to_model_input
from .models import ClipDiT, Decoder, Encoder, InverseDynamics


@dataclasses.dataclass
class TrainConfig:
    data_seed: int = 1234
    train_seed: int = 0
    demos_per_pair: int = 200
    speed_min: float = 0.045
    speed_max: float = 0.085
    # demos whose gripper starts up to approach_radius from the cube and moves to it first (the
    # state after a push of the cube before the grasp; issue 18), as a fraction of all demos
    approach_fraction: float = 0.0
    approach_radius: float = 0.10
    # demos whose gripper starts closed and empty on the expert's way between the usual start pose
    # and the hub, with the cube where approach demos put it: it opens, goes back (through the left
    # gap), grasps and goes on (the state a few actions after a push before the grasp; issue 18)
    recovery_fraction: float = 0.0
    # demos whose open gripper starts off the cube's centre by N(0, grasp_offset_sigma) per axis
    # (where actuation noise leaves it when it closes) and grasps it there: the cube, not the
    # gripper, is carried to the goal pose, and the open gripper then moves onto it (issue 18)
    grasp_offset_fraction: float = 0.0
    grasp_offset_sigma: float = 0.015
    latent_channels: int = 4
    latent_hw: int = 4
    latent_scale: float = 0.5
    image_size: int = 64  # tokenizer input (square); latent_hw = image_size / 16 for the own tokenizer
    # tokenizer
    tok_width: int = 64
    tok_steps: int = 2000
    tok_batch: int = 32
    tok_lr: float = 1e-3
    tok_fg_weight: float = 20.0
    tok_latent_noise: float = 0.05
    tok_probe_weight: float = 1.0
    tok_reg_weight: float = 1e-3
    tok_fg_threshold: float = 0.02  # |x - background| (in [-1,1] units) above which a pixel is foreground
    # DiT
    clip_frames: int = 8
    train_steps: int = 500
    dit_width: int = 128
    dit_depth: int = 6
    dit_heads: int = 4
    dit_steps: int = 6000
    dit_batch: int = 128
    dit_lr: float = 4e-4
    dit_warmup: int = 200
    ema_decay: float = 0.999
    # IDM
    idm_hidden: int = 256
    idm_steps: int = 3000
    idm_batch: int = 256
    idm_lr: float = 1e-3
    idm_latent_noise: float = 0.05

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        return (self.latent_channels, self.latent_hw, self.latent_hw)


def smoke_config() -> TrainConfig:
    return TrainConfig(
        demos_per_pair=2,
        tok_width=16,
        tok_steps=3,
        tok_batch=8,
        dit_width=32,
        dit_depth=1,
        dit_heads=2,
        dit_steps=3,
        dit_batch=8,
        dit_warmup=1,
        idm_hidden=32,
        idm_steps=3,
        idm_batch=8,
    )


def _lr_at(step: int, total: int, base: float, warmup: int) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    p = (step - warmup) / max(1, total - warmup)
    return base * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * p)))


def _norm_state(st: np.ndarray) -> np.ndarray:
    s = st.copy()
    s[:, [0, 1, 3, 4]] *= 2.5
    s[:, [2, 5]] = s[:, [2, 5]] * 2.0 - 1.0
    return s


class Logger:
    def __init__(self, quiet: bool = False):
        self.t0 = time.time()
        self.quiet = quiet
        self.tqdm = False  # set by Run when progress bars are on: print through tqdm.write

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            line = f"[{time.time() - self.t0:7.1f}s] {msg}"
            if self.tqdm:
                from tqdm import tqdm

                tqdm.write(line, file=sys.stderr)
            else:
                print(line, flush=True)


class StopTraining(Exception):
    """Raised after a checkpoint when Run.max_steps optimizer steps were taken in this invocation."""


@dataclasses.dataclass
class Run:
    """Run-time hooks of the training loops (none of them changes what a step computes).

    * device: where the models and latents live ("cpu", "cuda", "cuda:1");
    * ckpt_dir / ckpt_every: save ``{ckpt_dir}/{stage}.pt`` every ckpt_every steps and when a stage
      ends (models, optimiser, EMA, RNG states, step), and continue from it on the next call, so an
      interrupted run resumes exactly where its last checkpoint was (bit-identical on the CPU);
    * progress: a tqdm bar per stage;
    * max_steps: take at most this many optimizer steps in this invocation (all stages together),
      then checkpoint and raise StopTraining (time-limited jobs: run again with --resume).
    """

    device: str = "cpu"
    ckpt_dir: str | None = None
    ckpt_every: int = 0
    progress: bool = False
    max_steps: int | None = None
    steps_taken: int = 0

    def path(self, stage: str) -> str | None:
        return os.path.join(self.ckpt_dir, f"{stage}.pt") if self.ckpt_dir else None

    def load(self, stage: str) -> dict | None:
        p = self.path(stage)
        if p and os.path.exists(p):
            return torch.load(p, map_location="cpu", weights_only=False)
        return None

    def save(self, stage: str, state: dict) -> None:
        p = self.path(stage)
        if not p:
            return
        os.makedirs(self.ckpt_dir, exist_ok=True)
        tmp = p + ".tmp"
        torch.save(state, tmp)
        os.replace(tmp, p)

    def resume(self, stage: str, total: int, modules: dict, opt, rng, log) -> dict | None:
        """Loads `stage`'s checkpoint into `modules` (checkpoint key -> module), the optimizer and
        the RNGs, and returns it (None: no checkpoint, start at step 0)."""
        st = self.load(stage)
        if st is None:
            return None
        for key, m in modules.items():
            m.load_state_dict(st[key])
        opt.load_state_dict(st["opt"])
        _set_rng_state(rng, st["rng"], self.device)
        log(f"{stage}: resumed at step {int(st['step'])}/{total}")
        return st

    def checkpoint(self, step: int, modules: dict, opt, rng, **extra) -> dict:
        """The state `resume` loads: step, modules, optimizer, RNGs and `extra`."""
        return {"step": step, **{k: _cpu_state(m) for k, m in modules.items()}, "opt": _opt_state_cpu(opt),
                "rng": _rng_state(rng, self.device), **extra}

    def bar(self, stage: str, start: int, total: int):
        if not self.progress:
            return range(start, total)
        from tqdm import tqdm

        return tqdm(range(start, total), desc=stage, total=total, initial=start, unit="step", dynamic_ncols=True, file=sys.stderr)

    def after_step(self, stage: str, step: int, total: int, snapshot) -> None:
        """Called after optimizer step `step` (1-based); snapshot() builds the checkpoint state."""
        self.steps_taken += 1
        budget = self.max_steps is not None and self.steps_taken >= self.max_steps
        if self.ckpt_dir and ((self.ckpt_every and step % self.ckpt_every == 0) or step == total or budget):
            self.save(stage, snapshot())
        if budget and step < total:
            raise StopTraining(f"{stage}: stopped after {self.steps_taken} steps in this invocation (step {step}/{total})")


def _rng_state(rng: np.random.Generator, device: str) -> dict:
    st = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}
    if str(device).startswith("cuda"):
        st["cuda"] = torch.cuda.get_rng_state(torch.device(device))
    return st


def _set_rng_state(rng: np.random.Generator, st: dict, device: str) -> None:
    rng.bit_generator.state = st["numpy"]
    torch.set_rng_state(st["torch"])
    if "cuda" in st and str(device).startswith("cuda"):
        torch.cuda.set_rng_state(st["cuda"], torch.device(device))


def _cpu_state(m: nn.Module) -> dict:
    return {k: v.detach().to("cpu").clone() for k, v in m.state_dict().items()}


def _opt_state_cpu(opt: torch.optim.Optimizer) -> dict:
    def cpu(x):
        if isinstance(x, torch.Tensor):
            return x.detach().to("cpu").clone()
        if isinstance(x, dict):
            return {k: cpu(v) for k, v in x.items()}
        if isinstance(x, list):
            return [cpu(v) for v in x]
        return x

    return cpu(opt.state_dict())


def make_tokenizer(cfg: TrainConfig) -> tuple[Encoder, Decoder]:
    return Encoder(cfg.latent_channels, cfg.tok_width, cfg.image_size), Decoder(cfg.latent_channels, cfg.tok_width, cfg.image_size)


def make_dit(cfg: TrainConfig) -> ClipDiT:
    return ClipDiT(cfg.latent_shape, cfg.clip_frames, cfg.dit_width, cfg.dit_depth, cfg.dit_heads, cfg.train_steps)


def make_idm(cfg: TrainConfig, action_dim: int = len(world.ACTION_LAYOUT)) -> InverseDynamics:
    return InverseDynamics(int(np.prod(cfg.latent_shape)), action_dim, cfg.idm_hidden)


def standardise_probe(x: np.ndarray) -> np.ndarray:
    """Per-column zero mean / unit std (constant columns -> 0): probe targets of any dataset."""
    x = np.asarray(x, np.float32)
    mu = x.mean(0, keepdims=True)
    sd = x.std(0, keepdims=True)
    return np.where(sd > 1e-6, (x - mu) / np.where(sd > 1e-6, sd, 1.0), 0.0).astype(np.float32)


def train_tokenizer(
    ds: Dataset,
    cfg: TrainConfig,
    log: Logger,
    probe_targets: np.ndarray | None = None,
    background: np.ndarray | None = None,
    run: Run | None = None,
) -> tuple[Encoder, Decoder, dict]:
    """probe_targets [F, d] (default: the demo world's normalised state) and background
    (uint8 [H, W, 3] or float, default: the demo world's static scene) make it dataset-agnostic."""
    run = run or Run()
    dev = torch.device(run.device)
    torch.manual_seed(cfg.train_seed + 1)
    rng = np.random.default_rng(cfg.train_seed + 1)
    if probe_targets is None:
        probe_targets = _norm_state(ds.states)
    if background is None:
        background = world.background()
    c = cfg.latent_channels
    enc, dec = make_tokenizer(cfg)
    probe = nn.Linear(c * cfg.latent_hw * cfg.latent_hw, probe_targets.shape[1])
    with torch.no_grad():
        sub = ds.frames[:: max(1, len(ds.frames) // 2000)]
        mean = torch.from_numpy(to_model_input(sub)).mean(0, keepdim=True)
        enc.bg.copy_(mean)
        dec.bg.copy_(torch.atanh(mean.clamp(-0.999, 0.999)))
    enc.to(dev)
    dec.to(dev)
    probe.to(dev)
    params = list(enc.parameters()) + list(dec.parameters()) + list(probe.parameters())
    opt = torch.optim.Adam(params, lr=cfg.tok_lr)
    bg = torch.from_numpy(to_model_input(np.asarray(background)[None].astype(np.uint8))).to(dev)
    states = torch.from_numpy(np.asarray(probe_targets, np.float32)).to(dev)
    n = len(ds.frames)
    modules = {"enc": enc, "dec": dec, "probe": probe}
    st = run.resume("tokenizer", cfg.tok_steps, modules, opt, rng, log)
    start = int(st["step"]) if st else 0

    def snapshot(step):
        return run.checkpoint(step, modules, opt, rng)

    t0 = time.time()
    for it in run.bar("tokenizer", start, cfg.tok_steps):
        for g in opt.param_groups:
            g["lr"] = _lr_at(it, cfg.tok_steps, cfg.tok_lr, 100)
        idx = rng.integers(0, n, cfg.tok_batch)
        x = torch.from_numpy(to_model_input(ds.frames[idx])).to(dev)
        z = enc.raw(x)
        y = dec.raw(z + cfg.tok_latent_noise * torch.randn_like(z))
        fg = ((x - bg).abs().amax(1, keepdim=True) > cfg.tok_fg_threshold).float()
        w = 1.0 + cfg.tok_fg_weight * fg
        err = y - x
        rec = (w * (err.abs() + err**2)).mean()
        pl = F.mse_loss(probe(z.flatten(1)), states[torch.from_numpy(idx).to(dev)])
        reg = (z**2).mean()
        loss = rec + cfg.tok_probe_weight * pl + cfg.tok_reg_weight * reg
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if it % 250 == 0 or it == cfg.tok_steps - 1:
            log(f"tokenizer {it:5d}/{cfg.tok_steps} rec {rec.item():.5f} probe {pl.item():.4f} z2 {reg.item():.3f} ({time.time() - t0:.0f}s)")
        run.after_step("tokenizer", it + 1, cfg.tok_steps, lambda: snapshot(it + 1))
    enc.eval()
    dec.eval()
    # standardise: diffusion latent = latent_scale * encoder latent has per-channel zero mean, unit std
    with torch.no_grad():
        raw = encode_raw(enc, ds.frames, device=run.device)
        shift = raw.mean(dim=(0, 2, 3), keepdim=True)
        std = (raw - shift).std().item()
        scale = 1.0 / (cfg.latent_scale * std)
        for m in (enc, dec):
            m.shift.copy_(shift)
            m.scale.fill_(scale)
        x = torch.from_numpy(to_model_input(ds.frames[: min(n, 512)])).to(dev)
        recon = dec(enc(x)[0])
        mse = F.mse_loss(recon, x).item()
        fg = ((x - bg).abs().amax(1, keepdim=True) > cfg.tok_fg_threshold).float()
        fg_mse = (((recon - x) ** 2) * fg).sum().item() / max(1.0, 3 * fg.sum().item())
    info = {"recon_mse": mse, "recon_fg_mse": fg_mse, "raw_latent_std": std}
    log(f"tokenizer done: recon mse {mse:.5f}, foreground mse {fg_mse:.5f}, raw latent std {std:.3f}")
    return enc.to("cpu"), dec.to("cpu"), info


@torch.no_grad()
def encode_raw(enc: Encoder, frames_u8: np.ndarray, batch: int = 256, device: str = "cpu") -> torch.Tensor:
    out = []
    for k in range(0, len(frames_u8), batch):
        out.append(enc.raw(torch.from_numpy(to_model_input(frames_u8[k : k + batch])).to(device)))
    return torch.cat(out)


@torch.no_grad()
def encode(enc, frames_u8: np.ndarray, latent_scale: float, batch: int = 256, device: str = "cpu") -> torch.Tensor:
    """Diffusion latents of frames with any Cosmos-interface encoder (ours or a TorchScript file)."""
    out = []
    for k in range(0, len(frames_u8), batch):
        out.append(enc(torch.from_numpy(to_model_input(frames_u8[k : k + batch])).to(device))[0].float() * latent_scale)
    return torch.cat(out)


def train_dit(lat: torch.Tensor, ds: Dataset, cfg: TrainConfig, log: Logger, run: Run | None = None) -> tuple[ClipDiT, ClipDiT, dict]:
    run = run or Run()
    dev = torch.device(run.device)
    torch.manual_seed(cfg.train_seed + 2)
    rng = np.random.default_rng(cfg.train_seed + 2)
    model = make_dit(cfg)
    ema = copy.deepcopy(model)
    for p in ema.parameters():
        p.requires_grad_(False)
    model.to(dev)
    ema.to(dev)
    lat = lat.to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.dit_lr, weight_decay=0.0)
    wins = ds.windows(cfg.clip_frames)
    ar = np.arange(cfg.clip_frames)
    sab, s1m = model.sqrt_ab, model.sqrt_1mab
    running = 0.0
    modules = {"online": model, "ema": ema}
    st = run.resume("dit", cfg.dit_steps, modules, opt, rng, log)
    start = int(st["step"]) if st else 0
    if st:
        running = float(st["running"])

    def snapshot(step):
        return run.checkpoint(step, modules, opt, rng, running=running)

    t0 = time.time()
    for it in run.bar("dit", start, cfg.dit_steps):
        for g in opt.param_groups:
            g["lr"] = _lr_at(it, cfg.dit_steps, cfg.dit_lr, cfg.dit_warmup)
        idx = wins[rng.integers(0, len(wins), cfg.dit_batch)]
        x0 = lat[torch.from_numpy(idx[:, None] + ar).to(dev)]
        t = torch.randint(0, cfg.train_steps, (cfg.dit_batch,)).to(dev)
        eps = torch.randn_like(x0)
        a = sab[t].view(-1, 1, 1, 1, 1)
        s = s1m[t].view(-1, 1, 1, 1, 1)
        xt = a * x0 + s * eps
        target = s * x0 - a * eps
        pred = model.predict_f(xt, t)
        loss = F.mse_loss(pred, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        d = min(cfg.ema_decay, (1.0 + it) / (10.0 + it))
        with torch.no_grad():
            for pe, pm in zip(ema.parameters(), model.parameters()):
                pe.mul_(d).add_(pm.detach(), alpha=1.0 - d)
        running = loss.item() if it == 0 else 0.98 * running + 0.02 * loss.item()
        if it % 500 == 0 or it == cfg.dit_steps - 1:
            log(f"dit {it:6d}/{cfg.dit_steps} loss {running:.4f} ({time.time() - t0:.0f}s)")
        run.after_step("dit", it + 1, cfg.dit_steps, lambda: snapshot(it + 1))
    model.eval()
    ema.eval()
    return model.to("cpu"), ema.to("cpu"), {"final_loss": running}


def normalise_actions(a: np.ndarray, lo=None, hi=None) -> np.ndarray:
    """To [-1, 1] with per-dimension min/max (default: the demo world's ACTION_MIN / ACTION_MAX)."""
    lo = np.asarray(world.ACTION_MIN if lo is None else lo, np.float32)
    hi = np.asarray(world.ACTION_MAX if hi is None else hi, np.float32)
    return (a - lo) / (hi - lo) * 2.0 - 1.0


def denormalise_actions(a: np.ndarray, lo=None, hi=None) -> np.ndarray:
    lo = np.asarray(world.ACTION_MIN if lo is None else lo, np.float64)
    hi = np.asarray(world.ACTION_MAX if hi is None else hi, np.float64)
    return (np.asarray(a, np.float64) + 1.0) / 2.0 * (hi - lo) + lo


def train_idm(
    lat: torch.Tensor,
    ds: Dataset,
    cfg: TrainConfig,
    log: Logger,
    action_min=None,
    action_max=None,
    run: Run | None = None,
) -> tuple[InverseDynamics, dict]:
    run = run or Run()
    dev = torch.device(run.device)
    torch.manual_seed(cfg.train_seed + 3)
    rng = np.random.default_rng(cfg.train_seed + 3)
    idm = make_idm(cfg, ds.actions.shape[1]).to(dev)
    lat = lat.to(dev)
    opt = torch.optim.Adam(idm.parameters(), lr=cfg.idm_lr)
    tr = ds.transitions()
    acts = torch.from_numpy(normalise_actions(ds.actions, action_min, action_max)).to(dev)
    modules = {"idm": idm}
    st = run.resume("idm", cfg.idm_steps, modules, opt, rng, log)
    start = int(st["step"]) if st else 0

    def snapshot(step):
        return run.checkpoint(step, modules, opt, rng)

    t0 = time.time()
    for it in run.bar("idm", start, cfg.idm_steps):
        for g in opt.param_groups:
            g["lr"] = _lr_at(it, cfg.idm_steps, cfg.idm_lr, 100)
        k = torch.from_numpy(tr[rng.integers(0, len(tr), cfg.idm_batch)]).to(dev)
        sig = (cfg.idm_latent_noise * torch.rand(cfg.idm_batch, 1, 1, 1)).to(dev)
        za = lat[k] + sig * torch.randn_like(lat[k])
        zb = lat[k + 1] + sig * torch.randn_like(lat[k + 1])
        loss = F.mse_loss(idm.raw(za, zb), acts[k])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if it % 500 == 0 or it == cfg.idm_steps - 1:
            log(f"idm {it:5d}/{cfg.idm_steps} loss {loss.item():.5f} ({time.time() - t0:.0f}s)")
        run.after_step("idm", it + 1, cfg.idm_steps, lambda: snapshot(it + 1))
    idm.eval()
    with torch.no_grad():
        k = torch.from_numpy(tr).to(dev)
        pred = denormalise_actions(idm(lat[k], lat[k + 1]).cpu().numpy(), action_min, action_max)
        err = np.hypot(*(pred[:, :2] - ds.actions[tr, :2]).T)
        gerr = np.abs(pred[:, 7] - ds.actions[tr, 7])
    info = {"xy_err_mean_m": float(err.mean()), "xy_err_p99_m": float(np.quantile(err, 0.99)), "grip_err_mean": float(gerr.mean())}
    log(f"idm done: xy err mean {err.mean() * 100:.2f} cm, p99 {info['xy_err_p99_m'] * 100:.2f} cm, grip err {gerr.mean():.3f}")
    return idm.to("cpu"), info
