#!/usr/bin/env python3
"""Write a tiny random-weight model bundle with the exact cvp interfaces (docs/bundle-format.md).

Used by the tests: nothing here is trained. Deterministic for a given --seed.
    python scripts/make-random-bundle.py OUT_DIR [--tokenizer cosmos|none] [--clip-frames 4]
"""
import argparse
import math
import pathlib
from typing import Tuple

import torch
from torch import nn


class Encoder(nn.Module):
    """Cosmos CI-style: [B,3,H,W] in [-1,1] -> tuple whose first element is [B,C,H/8,W/8]."""

    def __init__(self, channels: int, stride: int):
        super().__init__()
        self.conv = nn.Conv2d(3, channels, kernel_size=stride, stride=stride)

    def forward(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        z = self.conv(x)
        return z, z


class Decoder(nn.Module):
    def __init__(self, channels: int, stride: int):
        super().__init__()
        self.deconv = nn.ConvTranspose2d(channels, 3, kernel_size=stride, stride=stride)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.deconv(z))


# A denoiser input beyond this magnitude (a latent far outside any tokenizer's range, though within
# the server's edge bound of 1e4) makes that sample's x0 NaN, as a real model overflowing would: the
# tests' way to poison one request of a batch (tests/serving.rs).
NAN_ABOVE = 1000.0


class Denoiser(nn.Module):
    """x0-predictor (x_t [B,T,C,h,w], t [B] int64) -> x0, mixing frames so gradients cross frames;
    NaN for a sample with an input beyond NAN_ABOVE."""

    def __init__(self, clip_frames: int, frame_numel: int, train_steps: int, hidden: int = 64, silu: bool = False):
        super().__init__()
        self.act = nn.SiLU() if silu else nn.Tanh()
        self.numel = clip_frames * frame_numel
        self.train_steps = train_steps
        self.nan_above = NAN_ABOVE
        self.inp = nn.Linear(self.numel, hidden)
        self.time = nn.Linear(8, hidden)
        self.out = nn.Linear(hidden, self.numel)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        b = x_t.shape[0]
        flat = x_t.reshape(b, self.numel)
        u = t.to(torch.float32).unsqueeze(1) / float(self.train_steps)
        freqs = torch.arange(4, dtype=torch.float32, device=x_t.device).unsqueeze(0) + 1.0
        emb = torch.cat([torch.sin(u * freqs * math.pi), torch.cos(u * freqs * math.pi)], dim=1)
        h = self.act(self.inp(flat) + self.time(emb))
        x0 = 0.5 * flat + 0.5 * torch.tanh(self.out(h))
        overflow = flat.abs().amax(dim=1, keepdim=True) > self.nan_above
        x0 = torch.where(overflow, torch.full_like(x0, float("nan")), x0)
        return x0.reshape(x_t.shape)


class InverseDynamics(nn.Module):
    def __init__(self, frame_numel: int, action_dim: int, hidden: int = 32):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2 * frame_numel, hidden), nn.Tanh(), nn.Linear(hidden, action_dim))

    def forward(self, z_t: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        b = z_t.shape[0]
        x = torch.cat([z_t.reshape(b, -1), z_next.reshape(b, -1)], dim=1)
        return torch.tanh(self.net(x))


class AdversarialInverseDynamics(nn.Module):
    """For the safety gate's tests: a constant safe pose (x = y = 0, z = 0.15 m, identity
    orientation, gripper 0.5), except for the transition into a frame whose last latent channel
    is near 100 k (only the goal frame of a plan is: its ends are the anchors), which gets fault
    k: 1 NaN, 2 a 30 cm jump, 3 a target 2 m outside the box, 4 a non-unit quaternion, 5 the
    quaternion's sign flipped. Outputs are normalised to [-1, 1] like every IDM's."""

    def forward(self, z_t: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        b = z_t.shape[0]
        signal = z_next.reshape(b, -1)[:, -1]
        mode = torch.round(signal / 100.0)
        on = (signal - 100.0 * mode).abs() < 10.0
        out = torch.zeros(b, 8, dtype=z_t.dtype, device=z_t.device)
        out[:, 6] = 1.0  # qw = 1
        nan = torch.full_like(signal, float("nan"))
        out[:, 0] = torch.where(on & (mode == 1), nan, out[:, 0])
        out[:, 0] = torch.where(on & (mode == 2), torch.full_like(signal, 0.6), out[:, 0])  # x = 0.3 m
        out[:, 0] = torch.where(on & (mode == 3), torch.full_like(signal, 4.0), out[:, 0])  # x = 2 m
        out[:, 3] = torch.where(on & (mode == 4), torch.full_like(signal, 0.5), out[:, 3])  # qx = 0.5
        out[:, 6] = torch.where(on & (mode == 5), torch.full_like(signal, -1.0), out[:, 6])  # qw = -1
        return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("out")
    p.add_argument("--tokenizer", choices=["cosmos", "none"], default="cosmos")
    p.add_argument("--clip-frames", type=int, default=4)
    p.add_argument("--channels", type=int, default=4)
    p.add_argument("--image-size", type=int, default=32)
    p.add_argument("--stride", type=int, default=8)
    p.add_argument("--state-dim", type=int, default=6, help="latent size when --tokenizer none")
    p.add_argument("--train-steps", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--separate-online", action="store_true", default=True)
    p.add_argument("--idm", choices=["random", "adversarial"], default="random",
                   help="adversarial: faults on demand for the safety gate's tests (AdversarialInverseDynamics)")
    p.add_argument("--denoiser", choices=["mlp-tanh-scripted", "mlp-silu-traced"], default="mlp-tanh-scripted",
                   help="the denoisers' activation and how they are exported (TorchScript script or trace)")
    a = p.parse_args()

    torch.manual_seed(a.seed)
    out = pathlib.Path(a.out)
    (out / "denoiser").mkdir(parents=True, exist_ok=True)
    if a.tokenizer == "cosmos":
        lat = [a.channels, a.image_size // a.stride, a.image_size // a.stride]
    else:
        lat = [a.state_dim, 1, 1]
    frame_numel = lat[0] * lat[1] * lat[2]
    action_dim = 8

    tok = ""
    if a.tokenizer == "cosmos":
        (out / "tokenizer").mkdir(exist_ok=True)
        torch.jit.script(Encoder(a.channels, a.stride)).save(str(out / "tokenizer/encoder.jit"))
        torch.jit.script(Decoder(a.channels, a.stride)).save(str(out / "tokenizer/decoder.jit"))
        tok = f"""[tokenizer]
kind = "cosmos"
encoder = "tokenizer/encoder.jit"
decoder = "tokenizer/decoder.jit"
input_height = {a.image_size}
input_width = {a.image_size}
latent_scale = 0.5
"""
    else:
        tok = '[tokenizer]\nkind = "none"\n'

    silu = a.denoiser == "mlp-silu-traced"
    ema = Denoiser(a.clip_frames, frame_numel, a.train_steps, silu=silu)
    online = Denoiser(a.clip_frames, frame_numel, a.train_steps, silu=silu)
    with torch.no_grad():  # online = EMA plus a small perturbation, as after training
        for po, pe in zip(online.parameters(), ema.parameters()):
            po.copy_(pe + 0.01 * torch.randn_like(pe))
    for name, m in (("ema", ema), ("online", online)):
        if silu:
            example = (torch.randn(2, a.clip_frames, *lat), torch.tensor([1, 2]))
            exported = torch.jit.trace(m, example)
        else:
            exported = torch.jit.script(m)
        exported.save(str(out / f"denoiser/{name}.jit"))
    idm = InverseDynamics(frame_numel, action_dim) if a.idm == "random" else AdversarialInverseDynamics()
    torch.jit.script(idm).save(str(out / "idm.jit"))

    (out / "bundle.toml").write_text(f"""name = "{'adversarial' if a.idm == 'adversarial' else 'random'}-{a.tokenizer}"
version = "0"
{tok}
[denoiser]
ema = "denoiser/ema.jit"
online = "denoiser/online.jit"
clip_frames = {a.clip_frames}
latent_shape = {lat}
default_sampling_steps = 20

[denoiser.schedule]
kind = "cosine"
train_steps = {a.train_steps}

[inverse_dynamics]
model = "idm.jit"
action_min = [-0.5, -0.5, 0.0, -1.0, -1.0, -1.0, -1.0, 0.0]
action_max = [0.5, 0.5, 0.3, 1.0, 1.0, 1.0, 1.0, 1.0]
control_rate_hz = 10.0

[training]
note = "random weights from scripts/make-random-bundle.py, seed {a.seed}"
""")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
