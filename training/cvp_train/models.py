"""Models of the demo bundle, written so that ``torch.jit.script`` exports them unchanged.

* ``Encoder`` / ``Decoder``: per-frame convolutional image tokenizer with the Cosmos
  image-tokenizer interface (encoder ``[B,3,H,W]`` in [-1,1] -> tuple whose first element is the
  latent ``[B,C,h,w]``; decoder latent -> ``[B,3,H,W]`` in [-1,1]). A standardisation
  (per-channel shift, global scale) measured on the training frames is folded into both so that
  the *diffusion* latent (encoder latent * latent_scale) has unit variance.
* ``ClipDiT``: an x0-predicting transformer over clips ``x_t [B,T,C,h,w]`` with adaLN-zero timestep
  conditioning; one token per latent frame. Internally it predicts ``F`` and returns
  ``x0 = sqrt(abar_t) x_t + sqrt(1-abar_t) F`` (the optimal-linear skip for unit-variance data,
  i.e. a v-prediction network presented as an x0-predictor), so the exported interface is
  exactly ``(x_t, t) -> x0``.
* ``InverseDynamics``: MLP on consecutive diffusion latents ``(z_t, z_{t+1}) -> a_norm [B,8]``
  clamped to [-1,1].
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F


# ----------------------------------------------------------------------------------------------
# Tokenizer
# ----------------------------------------------------------------------------------------------


class Encoder(nn.Module):
    """[B,3,S,S] -> space-to-depth 4x4 -> convs at S/4 / S/8 -> [B,C,S/16,S/16] (16x compression; S = 64 in the demo)."""

    def __init__(self, latent_channels: int = 4, width: int = 64, image_size: int = 64):
        super().__init__()
        w = width
        self.net = nn.Sequential(
            nn.PixelUnshuffle(4),  # [B,48,16,16]
            nn.Conv2d(48, w, 3, 1, 1), nn.SiLU(),
            nn.Conv2d(w, w, 3, 1, 1), nn.SiLU(),
            nn.Conv2d(w, w, 4, 2, 1), nn.SiLU(),  # 8
            nn.Conv2d(w, w, 4, 2, 1), nn.SiLU(),  # 4
            nn.Conv2d(w, w, 3, 1, 1), nn.SiLU(),
            nn.Conv2d(w, latent_channels, 1),
        )
        # learned scene image subtracted from the input (initialised with the mean training frame)
        self.bg = nn.Parameter(torch.zeros(1, 3, image_size, image_size))
        self.register_buffer("shift", torch.zeros(1, latent_channels, 1, 1))
        self.register_buffer("scale", torch.ones(1))

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x - self.bg)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor]:
        z = (self.net(x - self.bg) - self.shift) * self.scale
        return (z,)


class Decoder(nn.Module):
    """[B,C,S/16,S/16] -> convs at S/16 / S/8 / S/4 -> depth-to-space 4x4 -> [B,3,S,S] in [-1,1]."""

    def __init__(self, latent_channels: int = 4, width: int = 64, image_size: int = 64):
        super().__init__()
        w = width
        self.net = nn.Sequential(
            nn.Conv2d(latent_channels, w, 3, 1, 1), nn.SiLU(),
            nn.Conv2d(w, w, 3, 1, 1), nn.SiLU(),
            nn.Upsample(scale_factor=2.0, mode="nearest"),
            nn.Conv2d(w, w, 3, 1, 1), nn.SiLU(),  # 8
            nn.Upsample(scale_factor=2.0, mode="nearest"),
            nn.Conv2d(w, w, 3, 1, 1), nn.SiLU(),  # 16
            nn.Conv2d(w, w, 3, 1, 1), nn.SiLU(),
            nn.Conv2d(w, 48, 3, 1, 1),
            nn.PixelShuffle(4),  # [B,3,64,64]
        )
        # learned scene image (pre-tanh) the decoder adds its output to
        self.bg = nn.Parameter(torch.zeros(1, 3, image_size, image_size))
        self.register_buffer("shift", torch.zeros(1, latent_channels, 1, 1))
        self.register_buffer("scale", torch.ones(1))

    def raw(self, z_raw: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(z_raw) + self.bg)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(z / self.scale + self.shift) + self.bg)


# ----------------------------------------------------------------------------------------------
# Diffusion schedule
# ----------------------------------------------------------------------------------------------


def cosine_alphas_cumprod(n: int = 500) -> list[float]:
    """squaredcos_cap_v2 (float64 Python floats), exactly as in docs/sampler.md."""

    def abar(u: float) -> float:
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    out = []
    prod = 1.0
    for i in range(n):
        beta = min(1.0 - abar((i + 1) / n) / abar(i / n), 0.999)
        prod *= 1.0 - beta
        out.append(prod)
    return out


# ----------------------------------------------------------------------------------------------
# Clip DiT
# ----------------------------------------------------------------------------------------------


class Block(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.heads = heads
        self.head_dim = d // heads
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.fc1 = nn.Linear(d, mlp_ratio * d)
        self.fc2 = nn.Linear(mlp_ratio * d, d)
        self.ada = nn.Linear(d, 6 * d)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape[0], x.shape[1], x.shape[2]
        mod = self.ada(F.silu(c)).unsqueeze(1)
        sh1, sc1, g1, sh2, sc2, g2 = mod.chunk(6, dim=2)
        h = self.norm1(x) * (1.0 + sc1) + sh1
        qkv = self.qkv(h).reshape(b, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        att = torch.matmul(q, k.transpose(-2, -1)) * (1.0 / math.sqrt(self.head_dim))
        att = torch.softmax(att, dim=-1)
        o = torch.matmul(att, v).transpose(1, 2).reshape(b, n, d)
        x = x + g1 * self.proj(o)
        h = self.norm2(x) * (1.0 + sc2) + sh2
        x = x + g2 * self.fc2(F.gelu(self.fc1(h)))
        return x


class ClipDiT(nn.Module):
    def __init__(
        self,
        latent_shape: Tuple[int, int, int] = (4, 4, 4),
        max_frames: int = 8,
        width: int = 128,
        depth: int = 6,
        heads: int = 4,
        train_steps: int = 500,
    ):
        super().__init__()
        c, h, w = latent_shape
        self.frame_dim = c * h * w
        self.width = width
        self.max_frames = max_frames
        self.inp = nn.Linear(self.frame_dim, width)
        self.pos = nn.Parameter(torch.randn(max_frames, width) * 0.02)
        half = width // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs)
        self.t1 = nn.Linear(width, width)
        self.t2 = nn.Linear(width, width)
        self.blocks = nn.ModuleList([Block(width, heads) for _ in range(depth)])
        self.norm_out = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada_out = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, self.frame_dim)
        nn.init.zeros_(self.ada_out.weight)
        nn.init.zeros_(self.ada_out.bias)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        ac = torch.tensor(cosine_alphas_cumprod(train_steps), dtype=torch.float64)
        self.register_buffer("sqrt_ab", ac.sqrt().float())
        self.register_buffer("sqrt_1mab", (1.0 - ac).sqrt().float())

    def temb(self, t: torch.Tensor) -> torch.Tensor:
        arg = t.to(torch.float32).unsqueeze(1) * self.freqs.unsqueeze(0)
        e = torch.cat([torch.cos(arg), torch.sin(arg)], dim=1)
        return self.t2(F.silu(self.t1(e)))

    def predict_f(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        b, n = x_t.shape[0], x_t.shape[1]
        tok = self.inp(x_t.reshape(b, n, self.frame_dim)) + self.pos[:n].unsqueeze(0)
        c = self.temb(t)
        for blk in self.blocks:
            tok = blk(tok, c)
        sh, sc = self.ada_out(F.silu(c)).unsqueeze(1).chunk(2, dim=2)
        tok = self.norm_out(tok) * (1.0 + sc) + sh
        return self.out(tok).reshape(x_t.shape)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = self.sqrt_ab[t].reshape(-1, 1, 1, 1, 1)
        s = self.sqrt_1mab[t].reshape(-1, 1, 1, 1, 1)
        return a * x_t + s * self.predict_f(x_t, t)


# ----------------------------------------------------------------------------------------------
# Inverse dynamics
# ----------------------------------------------------------------------------------------------


class InverseDynamics(nn.Module):
    def __init__(self, frame_dim: int = 64, action_dim: int = 8, hidden: int = 256):
        super().__init__()
        self.frame_dim = frame_dim
        self.net = nn.Sequential(
            nn.Linear(2 * frame_dim, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, action_dim),
        )

    def raw(self, z_t: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        b = z_t.shape[0]
        return self.net(torch.cat([z_t.reshape(b, -1), z_next.reshape(b, -1)], dim=1))

    def forward(self, z_t: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        return torch.clamp(self.raw(z_t, z_next), -1.0, 1.0)
