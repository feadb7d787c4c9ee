"""Training loops for the tokenizer, the clip DiT and the inverse-dynamics model (CPU, seeded)."""

from __future__ import annotations

import copy
import dataclasses
import math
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
    latent_channels: int = 4
    latent_hw: int = 4
    latent_scale: float = 0.5
    # tokenizer
    tok_width: int = 64
    tok_steps: int = 2000
    tok_batch: int = 32
    tok_lr: float = 1e-3
    tok_fg_weight: float = 20.0
    tok_latent_noise: float = 0.05
    tok_probe_weight: float = 1.0
    tok_reg_weight: float = 1e-3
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

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            print(f"[{time.time() - self.t0:7.1f}s] {msg}", flush=True)


def train_tokenizer(ds: Dataset, cfg: TrainConfig, log: Logger) -> tuple[Encoder, Decoder, dict]:
    torch.manual_seed(cfg.train_seed + 1)
    rng = np.random.default_rng(cfg.train_seed + 1)
    c = cfg.latent_channels
    enc, dec = Encoder(c, cfg.tok_width), Decoder(c, cfg.tok_width)
    probe = nn.Linear(c * cfg.latent_hw * cfg.latent_hw, ds.states.shape[1])
    with torch.no_grad():
        sub = ds.frames[:: max(1, len(ds.frames) // 2000)]
        mean = torch.from_numpy(to_model_input(sub)).mean(0, keepdim=True)
        enc.bg.copy_(mean)
        dec.bg.copy_(torch.atanh(mean.clamp(-0.999, 0.999)))
    params = list(enc.parameters()) + list(dec.parameters()) + list(probe.parameters())
    opt = torch.optim.Adam(params, lr=cfg.tok_lr)
    bg = torch.from_numpy(to_model_input(world.background()[None].astype(np.uint8)))
    states = torch.from_numpy(_norm_state(ds.states))
    n = len(ds.frames)
    t0 = time.time()
    for it in range(cfg.tok_steps):
        for g in opt.param_groups:
            g["lr"] = _lr_at(it, cfg.tok_steps, cfg.tok_lr, 100)
        idx = rng.integers(0, n, cfg.tok_batch)
        x = torch.from_numpy(to_model_input(ds.frames[idx]))
        z = enc.raw(x)
        y = dec.raw(z + cfg.tok_latent_noise * torch.randn_like(z))
        fg = ((x - bg).abs().amax(1, keepdim=True) > 0.02).float()
        w = 1.0 + cfg.tok_fg_weight * fg
        err = y - x
        rec = (w * (err.abs() + err**2)).mean()
        pl = F.mse_loss(probe(z.flatten(1)), states[idx])
        reg = (z**2).mean()
        loss = rec + cfg.tok_probe_weight * pl + cfg.tok_reg_weight * reg
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if it % 250 == 0 or it == cfg.tok_steps - 1:
            log(f"tokenizer {it:5d}/{cfg.tok_steps} rec {rec.item():.5f} probe {pl.item():.4f} z2 {reg.item():.3f} ({time.time() - t0:.0f}s)")
    enc.eval()
    dec.eval()
    # standardise: diffusion latent = latent_scale * encoder latent has per-channel zero mean, unit std
    with torch.no_grad():
        raw = encode_raw(enc, ds.frames)
        shift = raw.mean(dim=(0, 2, 3), keepdim=True)
        std = (raw - shift).std().item()
        scale = 1.0 / (cfg.latent_scale * std)
        for m in (enc, dec):
            m.shift.copy_(shift)
            m.scale.fill_(scale)
        x = torch.from_numpy(to_model_input(ds.frames[: min(n, 512)]))
        recon = dec(enc(x)[0])
        mse = F.mse_loss(recon, x).item()
        fg = ((x - bg).abs().amax(1, keepdim=True) > 0.02).float()
        fg_mse = (((recon - x) ** 2) * fg).sum().item() / max(1.0, 3 * fg.sum().item())
    info = {"recon_mse": mse, "recon_fg_mse": fg_mse, "raw_latent_std": std}
    log(f"tokenizer done: recon mse {mse:.5f}, foreground mse {fg_mse:.5f}, raw latent std {std:.3f}")
    return enc, dec, info


@torch.no_grad()
def encode_raw(enc: Encoder, frames_u8: np.ndarray, batch: int = 256) -> torch.Tensor:
    out = []
    for k in range(0, len(frames_u8), batch):
        out.append(enc.raw(torch.from_numpy(to_model_input(frames_u8[k : k + batch]))))
    return torch.cat(out)


@torch.no_grad()
def encode(enc: Encoder, frames_u8: np.ndarray, latent_scale: float, batch: int = 256) -> torch.Tensor:
    out = []
    for k in range(0, len(frames_u8), batch):
        out.append(enc(torch.from_numpy(to_model_input(frames_u8[k : k + batch])))[0] * latent_scale)
    return torch.cat(out)


def train_dit(lat: torch.Tensor, ds: Dataset, cfg: TrainConfig, log: Logger) -> tuple[ClipDiT, ClipDiT, dict]:
    torch.manual_seed(cfg.train_seed + 2)
    rng = np.random.default_rng(cfg.train_seed + 2)
    model = ClipDiT(cfg.latent_shape, cfg.clip_frames, cfg.dit_width, cfg.dit_depth, cfg.dit_heads, cfg.train_steps)
    ema = copy.deepcopy(model)
    for p in ema.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.dit_lr, weight_decay=0.0)
    wins = ds.windows(cfg.clip_frames)
    ar = np.arange(cfg.clip_frames)
    sab, s1m = model.sqrt_ab, model.sqrt_1mab
    t0 = time.time()
    running = 0.0
    for it in range(cfg.dit_steps):
        for g in opt.param_groups:
            g["lr"] = _lr_at(it, cfg.dit_steps, cfg.dit_lr, cfg.dit_warmup)
        idx = wins[rng.integers(0, len(wins), cfg.dit_batch)]
        x0 = lat[torch.from_numpy(idx[:, None] + ar)]
        t = torch.randint(0, cfg.train_steps, (cfg.dit_batch,))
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
    model.eval()
    ema.eval()
    return model, ema, {"final_loss": running}


def normalise_actions(a: np.ndarray) -> np.ndarray:
    lo = np.asarray(world.ACTION_MIN, np.float32)
    hi = np.asarray(world.ACTION_MAX, np.float32)
    return (a - lo) / (hi - lo) * 2.0 - 1.0


def denormalise_actions(a: np.ndarray) -> np.ndarray:
    lo = np.asarray(world.ACTION_MIN, np.float64)
    hi = np.asarray(world.ACTION_MAX, np.float64)
    return (np.asarray(a, np.float64) + 1.0) / 2.0 * (hi - lo) + lo


def train_idm(lat: torch.Tensor, ds: Dataset, cfg: TrainConfig, log: Logger) -> tuple[InverseDynamics, dict]:
    torch.manual_seed(cfg.train_seed + 3)
    rng = np.random.default_rng(cfg.train_seed + 3)
    fd = int(np.prod(cfg.latent_shape))
    idm = InverseDynamics(fd, len(world.ACTION_LAYOUT), cfg.idm_hidden)
    opt = torch.optim.Adam(idm.parameters(), lr=cfg.idm_lr)
    tr = ds.transitions()
    acts = torch.from_numpy(normalise_actions(ds.actions))
    t0 = time.time()
    for it in range(cfg.idm_steps):
        for g in opt.param_groups:
            g["lr"] = _lr_at(it, cfg.idm_steps, cfg.idm_lr, 100)
        k = torch.from_numpy(tr[rng.integers(0, len(tr), cfg.idm_batch)])
        sig = cfg.idm_latent_noise * torch.rand(cfg.idm_batch, 1, 1, 1)
        za = lat[k] + sig * torch.randn_like(lat[k])
        zb = lat[k + 1] + sig * torch.randn_like(lat[k + 1])
        loss = F.mse_loss(idm.raw(za, zb), acts[k])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if it % 500 == 0 or it == cfg.idm_steps - 1:
            log(f"idm {it:5d}/{cfg.idm_steps} loss {loss.item():.5f} ({time.time() - t0:.0f}s)")
    idm.eval()
    with torch.no_grad():
        k = torch.from_numpy(tr)
        pred = denormalise_actions(idm(lat[k], lat[k + 1]).numpy())
        err = np.hypot(*(pred[:, :2] - ds.actions[tr, :2]).T)
        gerr = np.abs(pred[:, 7] - ds.actions[tr, 7])
    info = {"xy_err_mean_m": float(err.mean()), "xy_err_p99_m": float(np.quantile(err, 0.99)), "grip_err_mean": float(gerr.mean())}
    log(f"idm done: xy err mean {err.mean() * 100:.2f} cm, p99 {info['xy_err_p99_m'] * 100:.2f} cm, grip err {gerr.mean():.3f}")
    return idm, info
