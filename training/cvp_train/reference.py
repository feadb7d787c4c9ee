"""Python reference sampler: a plain PyTorch (eager) implementation of docs/sampler.md.

It loads the same TorchScript files as the Rust server and follows the same noise derivation, so
for one request (same bundle, start/goal latents, options and seed) it gives the same merged
latent plan (relative difference <= 1e-4 on the CPU).

CLI (writes the merged plan [L,C,h,w] as .npy and/or JSON):

    python -m cvp_train.reference --bundle bundles/demo \
        --start examples/start.png --goal examples/goal.png \
        --method compositional --message-passing sync_async --factors 3 --steps 100 \
        --guidance-weight 0.6 --discount 0.6 --seed 7 --out plan.npy --json plan.json

``--start`` / ``--goal`` accept a latent frame [C,h,w] as ``.npy`` or JSON (``{"shape": [...],
"data": [...]}`` or a nested list), or an image (``.png`` / ``.jpg``) that is encoded with the
bundle's tokenizer (resized to the input size first, bilinear, if needed).
"""

from __future__ import annotations

import os

# MKL strict reproducibility, as cvp-server sets it for itself (cvp_planner::
# configure_reproducibility): GEMM rows then do not depend on how many rows share a call. Set
# before torch is imported; MKL reads it on its first call, so it also holds for processes that
# imported torch earlier but import the reference before running any model.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tomllib  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

# TorchScript graph optimisation off, as cvp-server runs every module (cvp_planner::
# configure_thread): optimised, the profiling executor swaps in autodiff subgraphs after the first
# calls, whose input gradient rounds differently, so a call's bits would depend on the calls
# before it. The switch is per thread: `ensure_executor_settings` sets it on other threads.
torch._C._set_graph_executor_optimize(False)


def ensure_executor_settings() -> None:
    """The executor setting above, on the calling thread (call it on threads that run modules)."""
    torch._C._set_graph_executor_optimize(False)

MASK64 = (1 << 64) - 1

METHODS = ("compositional", "diffcollage", "unguided")
MESSAGE_PASSING = ("sync_async", "sync", "async")


# ----------------------------------------------------------------------------------------------
# Noise derivation
# ----------------------------------------------------------------------------------------------


def splitmix64(z: int) -> int:
    z = (z + 0x9E3779B97F4A7C15) & MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def noise_seed(seed: int, stream: int) -> int:
    return splitmix64((seed & MASK64) ^ splitmix64(stream & MASK64)) & ((1 << 63) - 1)


def draw_noise(seed: int, stream: int, shape) -> torch.Tensor:
    torch.manual_seed(noise_seed(seed, stream))
    return torch.randn(list(shape), dtype=torch.float32)


# ----------------------------------------------------------------------------------------------
# Schedule and timesteps
# ----------------------------------------------------------------------------------------------


def alphas_cumprod(n: int) -> list[float]:
    def abar(u: float) -> float:
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    out, prod = [], 1.0
    for i in range(n):
        beta = min(1.0 - abar((i + 1) / n) / abar(i / n), 0.999)
        prod *= 1.0 - beta
        out.append(prod)
    return out


def timesteps(n_train: int, k_steps: int) -> list[int]:
    if not 1 <= k_steps <= n_train:
        raise ValueError(f"sampling steps must be in [1, {n_train}]")
    if k_steps == 1:
        return [n_train - 1]
    km1 = k_steps - 1
    return [(2 * (n_train - 1) * (km1 - k) + km1) // (2 * km1) for k in range(k_steps)]


@dataclasses.dataclass
class StepCoefs:
    t: int
    abar_t: float
    abar_prev: float
    sigma: float

    @property
    def sqrt_abar_t(self) -> float:
        return math.sqrt(self.abar_t)

    @property
    def sqrt_1m_abar_t(self) -> float:
        return math.sqrt(1.0 - self.abar_t)

    @property
    def sqrt_abar_prev(self) -> float:
        return math.sqrt(self.abar_prev)

    @property
    def dir_coef(self) -> float:
        return math.sqrt(max(1.0 - self.abar_prev - self.sigma * self.sigma, 0.0))

    # mu = x0_weight * x0 + x_t_weight * x_t: the DDIM mean with its scalars folded in float64
    # (planner/src/schedule.rs, DdimCoefficients).
    @property
    def x0_weight(self) -> float:
        return self.sqrt_abar_prev - self.dir_coef * self.sqrt_abar_t / self.sqrt_1m_abar_t

    @property
    def x_t_weight(self) -> float:
        return self.dir_coef / self.sqrt_1m_abar_t


def step_coefs(ac: list[float], ts: list[int]) -> list[StepCoefs]:
    out = []
    for k, t in enumerate(ts):
        a_t = ac[t]
        a_prev = ac[ts[k + 1]] if k + 1 < len(ts) else 1.0
        sigma = math.sqrt((1.0 - a_prev) / (1.0 - a_t)) * math.sqrt(max(1.0 - a_t / a_prev, 0.0))
        out.append(StepCoefs(t, a_t, a_prev, sigma))
    return out


def ddim_mean(x_t: torch.Tensor, x0: torch.Tensor, c: StepCoefs) -> torch.Tensor:
    """DDIM mean (eta = 1) of x_t given the Tweedie estimate x0, scalar weights."""
    return x0 * c.x0_weight + x_t * c.x_t_weight


# ----------------------------------------------------------------------------------------------
# Bundle
# ----------------------------------------------------------------------------------------------


class Bundle:
    def __init__(self, bundle_dir: str):
        self.dir = bundle_dir
        with open(os.path.join(bundle_dir, "bundle.toml"), "rb") as f:
            self.manifest = tomllib.load(f)
        m = self.manifest
        tok = m.get("tokenizer", {"kind": "none"})
        self.has_tokenizer = tok.get("kind", "none") != "none"
        if self.has_tokenizer:
            self.encoder = torch.jit.load(os.path.join(bundle_dir, tok["encoder"])).eval()
            self.decoder = torch.jit.load(os.path.join(bundle_dir, tok["decoder"])).eval()
            self.input_hw = (int(tok["input_height"]), int(tok["input_width"]))
            self.latent_scale = float(tok.get("latent_scale", 1.0))
        d = m["denoiser"]
        self.ema = torch.jit.load(os.path.join(bundle_dir, d["ema"])).eval()
        self.online = torch.jit.load(os.path.join(bundle_dir, d["online"])).eval() if "online" in d else self.ema
        self.clip_frames = int(d["clip_frames"])
        self.latent_shape = tuple(int(x) for x in d["latent_shape"])
        self.default_steps = int(d.get("default_sampling_steps", 50))
        self.train_steps = int(d.get("schedule", {}).get("train_steps", 500))
        idm = m["inverse_dynamics"]
        self.idm = torch.jit.load(os.path.join(bundle_dir, idm["model"])).eval()
        self.action_min = np.asarray(idm["action_min"], np.float64)
        self.action_max = np.asarray(idm["action_max"], np.float64)
        self.action_layout = list(idm.get("action_layout", ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]))
        self.control_rate_hz = float(idm.get("control_rate_hz", 10.0))
        self.alphas_cumprod = alphas_cumprod(self.train_steps)

    # -- tokenizer helpers -------------------------------------------------------------------

    @torch.no_grad()
    def encode_images(self, images_u8: np.ndarray) -> torch.Tensor:
        """uint8 [B,H,W,3] -> diffusion latents [B,C,h,w]."""
        # the server's float32 arithmetic (planner/src/observation.rs, to_pixels): v / 255 * 2 - 1
        x = torch.from_numpy(np.ascontiguousarray(images_u8.transpose(0, 3, 1, 2))).float() / 255.0 * 2.0 - 1.0
        out = self.encoder(x)
        z = out[0] if isinstance(out, (tuple, list)) else out
        return z * self.latent_scale

    @torch.no_grad()
    def decode_latents(self, z: torch.Tensor) -> np.ndarray:
        """diffusion latents [B,C,h,w] -> uint8 [B,H,W,3]."""
        y = self.decoder(z / self.latent_scale)
        y = ((y.clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
        return y.permute(0, 2, 3, 1).numpy()

    def load_image(self, path_or_bytes) -> np.ndarray:
        from PIL import Image
        import io

        if isinstance(path_or_bytes, (bytes, bytearray)):
            im = Image.open(io.BytesIO(path_or_bytes))
        else:
            im = Image.open(path_or_bytes)
        im = im.convert("RGB")
        h, w = self.input_hw
        if im.size != (w, h):
            im = im.resize((w, h), Image.BILINEAR)
        return np.asarray(im, np.uint8)

    @torch.no_grad()
    def actions(self, plan: torch.Tensor) -> np.ndarray:
        """Inverse dynamics on consecutive merged frames -> denormalised actions [L-1, A]."""
        a = self.idm(plan[:-1].contiguous(), plan[1:].contiguous()).double().numpy()
        return (a + 1.0) / 2.0 * (self.action_max - self.action_min) + self.action_min


# ----------------------------------------------------------------------------------------------
# Sampler
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Options:
    method: str = "compositional"
    message_passing: str = "sync_async"
    factors: int = 3
    sampling_steps: int = 100
    guidance_weight: float = 0.6
    discount: float = 0.6
    seed: int = 0
    # cvp-server's --replay-block-factors (replay-exact execution, the default): compositional
    # steps run the denoisers on zero-padded blocks of this many factors; 0: on the request's own
    # factors. The bits of a plan depend on it (docs/sampler.md, "Replay-exact execution").
    replay_block_factors: int = 12


def blocks(x: torch.Tensor, block: int) -> list[torch.Tensor]:
    """`x` [F, ...] as blocks of `block` rows, the last one zero-padded (BlockForwards::blocks)."""
    out = []
    for k in range(0, x.shape[0], block):
        rows = x[k:k + block]
        pad = torch.zeros((block - rows.shape[0],) + tuple(rows.shape[1:]), dtype=rows.dtype)
        out.append(torch.cat([rows, pad]))
    return out


def guided_calls(bundle, x: torch.Tensor, tt: torch.Tensor, block: int, loss_fn):
    """The EMA forward (autograd), the online forward and the guidance backward of one step, as
    the server runs them: on blocks of `block` factors, or on the request's factors (0). `loss_fn`
    maps (x0, x0_hat) to (loss, vjp). Returns (x0, loss, grad)."""
    n = x.shape[0]
    if not block:
        xg = x.detach().requires_grad_(True)
        x0 = bundle.ema(xg, tt)
        with torch.no_grad():
            x0_hat = bundle.online(x.detach(), tt)
            loss, vjp = loss_fn(x0.detach(), x0_hat)
        (grad,) = torch.autograd.grad((x0 * vjp).sum(), xg)
        return x0.detach(), loss, grad
    xs = [b.requires_grad_(True) for b in blocks(x.detach(), block)]
    ts = blocks(tt, block)
    outs = [bundle.ema(xb, tb) for xb, tb in zip(xs, ts)]
    with torch.no_grad():
        x0 = torch.cat([o.detach() for o in outs])[:n]
        x0_hat = torch.cat([bundle.online(xb.detach(), tb) for xb, tb in zip(xs, ts)])[:n]
        loss, vjp = loss_fn(x0, x0_hat)
    grads = [torch.autograd.grad((o * v).sum(), xb)[0] for o, v, xb in zip(outs, blocks(vjp, block), xs)]
    return x0, loss, torch.cat(grads)[:n]


@dataclasses.dataclass
class PlanOut:
    plan: torch.Tensor  # merged [L,C,h,w]
    factors: torch.Tensor  # final factors [n,T,C,h,w] (DiffCollage: split of the merged plan)
    boundary_residual: float  # final factors (DiffCollage: last step's Tweedie factors before averaging)
    start_residual: float
    goal_residual: float
    progress: list  # per step dicts: step, timestep, boundary_residual, loss
    sampling_seconds: float


def split(z: torch.Tensor, n: int, T: int) -> torch.Tensor:
    return torch.stack([z[i * (T - 1) : i * (T - 1) + T] for i in range(n)])


def merge(x: torch.Tensor) -> torch.Tensor:
    n, T = x.shape[0], x.shape[1]
    frames = [x[0, k] for k in range(T)]
    for i in range(1, n):
        frames[-1] = (frames[-1] + x[i, 0]) / 2.0
        frames.extend(x[i, k] for k in range(1, T))
    return torch.stack(frames)


def rms(x: torch.Tensor) -> float:
    return float(torch.sqrt(torch.mean(x.double() ** 2))) if x.numel() else 0.0


def boundary_rms(x: torch.Tensor) -> float:
    if x.shape[0] < 2:
        return 0.0
    return rms(x[:-1, -1] - x[1:, 0])


# The server batches requests along the factor axis and computes every per-request quantity so
# that it does not depend on the batch (planner/src/batch.rs, guidance.rs). The sampler is
# sensitive to rounding over hundreds of steps, so the reference performs the same arithmetic for
# its one request: end frames as rows [2n, D], neighbours picked by row, the losses' reductions
# in float64, added in the server's order, with their gradients in closed form and the row scales
# rounded to float32, per-factor inner products added
# on the host in float64, scalars as float32 columns [n, 1, 1, 1, 1]. docs/sampler.md states the
# contract.


def _sequential_sum(v: torch.Tensor) -> torch.Tensor:
    """Sums over the last dimension, adding in index order as the server's host loops do
    (torch's CPU cumsum is one sequential pass in the dtype's accumulator)."""
    return v.cumsum(-1)[..., -1]


def _column(value: float, n: int) -> torch.Tensor:
    """A per-request scalar as the server's float32 column [n, 1, 1, 1, 1]."""
    return torch.tensor([value] * n, dtype=torch.float32).reshape(n, 1, 1, 1, 1)


def _host_sum(values) -> float:
    """The server's per-request host sum: float64, in factor order (a plain loop: Python's sum()
    compensates, the server does not)."""
    acc = 0.0
    for v in values:
        acc += v
    return acc


def end_frames(x: torch.Tensor) -> torch.Tensor:
    """[n, T, C, h, w] -> [2n, D]: row 2j = A_j x_j (first frame), row 2j+1 = B_j x_j (last)."""
    T = x.shape[1]
    return x[:, 0 :: T - 1].flatten(0, 1).flatten(1)


def neighbour_rows(n: int) -> torch.Tensor:
    """For each end-frame row, its row in cat([end frames [2n], start, goal])."""
    rows = []
    for j in range(n):
        rows.append(2 * n if j == 0 else 2 * j - 1)  # A_j x_j meets B_{j-1} x_{j-1} (or s)
        rows.append(2 * n + 1 if j == n - 1 else 2 * j + 2)  # B_j x_j meets A_{j+1} x_{j+1} (or g)
    return torch.tensor(rows, dtype=torch.int64)


def chain_residuals(ends: torch.Tensor, neighbours: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """Rows of Sigma^-1 x - eta (c_i = 1): A_i x_i - B_{i-1} x_{i-1} (A_1 x_1 - s), B_i x_i -
    A_{i+1} x_{i+1} (B_n x_n - g), [2n, D]; the other side read from `neighbours`."""
    n = ends.shape[0] // 2
    return ends - torch.cat([neighbours, anchors]).index_select(0, neighbour_rows(n))


def sync_loss(residuals: torch.Tensor):
    """L_sync = ||Sigma^-1 x - eta|| (float64) and its gradient w.r.t. the end frames: w S / L, w = 2
    for inner rows (each inner mismatch appears once from each side), 1 for the anchor rows; the
    server's host arithmetic: squares summed in float64, the row scale rounded to float32."""
    n = residuals.shape[0] // 2
    loss = _sequential_sum(residuals.double().square().flatten()).sqrt()
    w = torch.tensor(
        [v for j in range(n) for v in (1.0 if j == 0 else 2.0, 1.0 if j == n - 1 else 2.0)],
        dtype=torch.float64,
    )
    scale = (w / loss.clamp_min(1e-15)).float()
    return loss, residuals * scale.unsqueeze(1)


def async_loss(ends: torch.Tensor, x0_hat: torch.Tensor, anchors: torch.Tensor, gamma: float):
    """L_async (anchors + gamma^i ||sg(B_i x^_i) - A_{i+1} x_{i+1}|| + gamma^{n-i} ||B_i x_i -
    sg(A_{i+1} x^_{i+1})||, float64) and its gradient w.r.t. the end frames: w Y / ||Y|| per row,
    with each row's norm in float64 and its scale rounded to float32."""
    n = ends.shape[0] // 2
    residuals = chain_residuals(ends, end_frames(x0_hat.detach()), anchors)
    w = []
    for k in range(n):
        w.append(1.0 if k == 0 else gamma ** float(k))  # into factor k+1 over boundary i = k
        w.append(1.0 if k == n - 1 else gamma ** float(n - k - 1))  # back over boundary i = k+1
    weights = torch.tensor(w, dtype=torch.float32).double()  # float32 weights, as the server's
    norms = _sequential_sum(residuals.double().square()).sqrt()
    loss = _sequential_sum(norms * weights)
    return loss, residuals * (weights / norms.clamp_min(1e-30)).float().unsqueeze(1)


def scatter_end_frames(ends_grad: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """[2n, D] end-frame gradient -> [n, T, C, h, w], zero on the other frames."""
    n, T = like.shape[0], like.shape[1]
    grad = torch.zeros_like(like)
    grad[:, 0 :: T - 1].copy_(ends_grad.view(n, 2, *like.shape[2:]))
    return grad


def guidance_loss(x0: torch.Tensor, x0_hat: torch.Tensor, s, g, mp: str, gamma: float):
    """Per-request loss [1] and its gradient w.r.t. the factors x0 [n, T, C, h, w]."""
    ends = end_frames(x0)
    anchors = torch.stack([s, g]).flatten(1)
    residuals = chain_residuals(ends, ends, anchors)
    if mp == "sync_async":
        (ls, gs), (la, ga) = sync_loss(residuals), async_loss(ends, x0_hat, anchors, gamma)
        loss, grad = ls + la, gs + ga
    elif mp == "sync":
        loss, grad = sync_loss(residuals)
    elif mp == "async":
        loss, grad = async_loss(ends, x0_hat, anchors, gamma)
    else:
        raise ValueError(f"unknown message passing {mp!r}")
    return loss, scatter_end_frames(grad, x0)


def guided_mean(x_t: torch.Tensor, x0: torch.Tensor, c: StepCoefs) -> torch.Tensor:
    """The DDIM mean as the server's batched step computes it (float32 columns)."""
    n = x_t.shape[0]
    return (x0 * _column(c.x0_weight, n)).addcmul(x_t, _column(c.x_t_weight, n))


def dsg_step(mu: torch.Tensor, grad: torch.Tensor, eps: torch.Tensor, sigma: float, g_r: float) -> torch.Tensor:
    """Diffusion Sphere Guidance: d* = -r grad/||grad||, d_m = d_s + g_r (d* - d_s), x = mu + r
    d_m/||d_m||, as the server computes it: with c = (1 - g_r) sigma and k = -g_r r / ||grad||,
    ||d_m||^2 from the inner products <eps, eps>, <eps, grad>, <grad, grad> and x = mu + (r c /
    ||d_m||) eps + (r k / ||d_m||) grad."""
    n = mu.shape[0]
    radius = math.sqrt(mu.numel()) * sigma
    products = torch.stack([eps * eps, eps * grad, grad * grad]).flatten(2).sum(2).tolist()
    eps_eps, eps_grad, grad_grad = (_host_sum(row) for row in products)
    c = (1.0 - g_r) * sigma
    k = -g_r * radius / max(math.sqrt(grad_grad), 1e-12)
    d_m_squared = c * c * eps_eps + 2.0 * c * k * eps_grad + k * k * grad_grad
    scale = radius / max(math.sqrt(max(d_m_squared, 0.0)), 1e-12)
    return mu.addcmul(eps, _column(scale * c, n)).addcmul(grad, _column(scale * k, n))


def sample(bundle: Bundle, s: torch.Tensor, g: torch.Tensor, opt: Options, progress_cb=None) -> PlanOut:
    """Run one request; s, g are diffusion latent frames [C,h,w]."""
    if opt.method not in METHODS:
        raise ValueError(f"unknown method {opt.method!r}")
    n, T = int(opt.factors), bundle.clip_frames
    if n < 1:
        raise ValueError("factors must be >= 1")
    shape = bundle.latent_shape
    L = n * (T - 1) + 1
    s = s.to(torch.float32).reshape(shape)
    g = g.to(torch.float32).reshape(shape)
    coefs = step_coefs(bundle.alphas_cumprod, timesteps(bundle.train_steps, int(opt.sampling_steps)))
    seed = int(opt.seed) & MASK64
    # guidance weight and discount travel as float32 in the API (PlanOptions): use those values
    g_r = float(np.float32(opt.guidance_weight))
    gamma = float(np.float32(opt.discount))
    t0 = time.perf_counter()
    z = draw_noise(seed, 0, (L,) + shape)
    progress = []

    if opt.method == "diffcollage":
        zt = z
        for k, c in enumerate(coefs):
            tt = torch.full((n,), c.t, dtype=torch.int64)
            with torch.no_grad():
                x0f = bundle.ema(split(zt, n, T), tt)
            br = boundary_rms(x0f)
            x0 = merge(x0f)
            x0[0] = s
            x0[L - 1] = g
            mu = ddim_mean(zt, x0, c)
            eps = draw_noise(seed, k + 1, (L,) + shape)
            zt = mu + eps * c.sigma if c.sigma > 0 else mu
            rec = {"step": k + 1, "timestep": c.t, "boundary_residual": br, "loss": 0.0}
            progress.append(rec)
            if progress_cb:
                progress_cb(rec, x0)
        plan = zt
        xf = split(plan, n, T)
        # the merged chain agrees with itself by construction: report the disagreement of the
        # last step's per-factor Tweedie estimates before averaging (as the server does)
        final_br = br
    else:
        x = split(z, n, T).contiguous()
        for k, c in enumerate(coefs):
            tt = torch.full((n,), c.t, dtype=torch.int64)
            eps = draw_noise(seed, k + 1, (n, T) + shape)
            if opt.method == "unguided":
                with torch.no_grad():
                    x0 = bundle.ema(x, tt)
                mu = ddim_mean(x, x0, c)
                x = mu + eps * c.sigma if c.sigma > 0 else mu
                lval = 0.0
            else:
                x0, loss, grad = guided_calls(
                    bundle, x, tt, opt.replay_block_factors,
                    lambda x0, x0_hat: guidance_loss(x0, x0_hat, s, g, opt.message_passing, gamma))
                lval = float(loss)
                with torch.no_grad():
                    x = dsg_step(guided_mean(x, x0, c), grad, eps, c.sigma, g_r)
            rec = {"step": k + 1, "timestep": c.t, "boundary_residual": boundary_rms(x0), "loss": lval}
            progress.append(rec)
            if progress_cb:
                progress_cb(rec, merge(x0))
        xf = x
        plan = merge(x)
        final_br = boundary_rms(xf)
    dt = time.perf_counter() - t0
    return PlanOut(
        plan=plan.detach(),
        factors=xf.detach(),
        boundary_residual=final_br,
        start_residual=rms(xf[0, 0] - s),
        goal_residual=rms(xf[-1, -1] - g),
        progress=progress,
        sampling_seconds=dt,
    )


# ----------------------------------------------------------------------------------------------
# IO helpers and CLI
# ----------------------------------------------------------------------------------------------


def tensor_to_json(t) -> dict:
    a = np.asarray(t, np.float32)
    return {"shape": list(a.shape), "data": [float(v) for v in a.reshape(-1)]}


def load_latent_or_image(bundle: Bundle, path: str) -> torch.Tensor:
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npy":
        return torch.from_numpy(np.load(path).astype(np.float32)).reshape(bundle.latent_shape)
    if ext == ".json":
        with open(path) as f:
            obj = json.load(f)
        if isinstance(obj, dict):
            arr = np.asarray(obj["data"], np.float32).reshape(obj.get("shape", bundle.latent_shape))
        else:
            arr = np.asarray(obj, np.float32)
        return torch.from_numpy(arr).reshape(bundle.latent_shape)
    if not bundle.has_tokenizer:
        raise SystemExit(f"{path}: images need a bundle with a tokenizer")
    return bundle.encode_images(bundle.load_image(path)[None])[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="bundles/demo")
    ap.add_argument("--start", required=True)
    ap.add_argument("--goal", required=True)
    ap.add_argument("--method", choices=METHODS, default="compositional")
    ap.add_argument("--message-passing", choices=MESSAGE_PASSING, default="sync_async")
    ap.add_argument("--factors", type=int, default=3)
    ap.add_argument("--steps", type=int, default=None, help="sampling steps (bundle default if omitted)")
    ap.add_argument("--guidance-weight", type=float, default=0.6)
    ap.add_argument("--discount", type=float, default=0.6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="merged latent plan [L,C,h,w] as .npy")
    ap.add_argument("--json", help="plan, actions and stats as JSON")
    ap.add_argument("--frames", help="directory for decoded PNG frames")
    ap.add_argument("--sheet", help="contact sheet PNG of the decoded plan")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    b = Bundle(a.bundle)
    image = lambda p: os.path.splitext(p)[1].lower() not in (".npy", ".json")  # noqa: E731
    if image(a.start) and image(a.goal) and b.has_tokenizer:
        # one encoder call for both images, as the server encodes a request's start and goal
        lat = b.encode_images(np.stack([b.load_image(a.start), b.load_image(a.goal)]))
        s, g = lat[0], lat[1]
    else:
        s = load_latent_or_image(b, a.start)
        g = load_latent_or_image(b, a.goal)
    opt = Options(a.method, a.message_passing, a.factors, a.steps or b.default_steps, a.guidance_weight, a.discount, a.seed)
    out = sample(b, s, g, opt)
    acts = b.actions(out.plan)
    stats = {
        "sampling_seconds": out.sampling_seconds,
        "boundary_residual": out.boundary_residual,
        "start_residual": out.start_residual,
        "goal_residual": out.goal_residual,
        "seed": opt.seed,
        "method": opt.method,
        "message_passing": opt.message_passing,
        "sampling_steps": opt.sampling_steps,
        "factors": opt.factors,
    }
    if a.out:
        np.save(a.out, out.plan.numpy())
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {
                    "latent_plan": tensor_to_json(out.plan),
                    "actions": [{"time_s": k / b.control_rate_hz, "values": [float(v) for v in row]} for k, row in enumerate(acts)],
                    "action_layout": b.action_layout,
                    "stats": stats,
                    "progress": out.progress,
                },
                f,
            )
    if a.frames and b.has_tokenizer:
        from PIL import Image

        os.makedirs(a.frames, exist_ok=True)
        for k, fr in enumerate(b.decode_latents(out.plan)):
            Image.fromarray(fr).save(os.path.join(a.frames, f"frame_{k:03d}.png"))
    if a.sheet and b.has_tokenizer:
        from PIL import Image

        Image.fromarray(contact_sheet(b.decode_latents(out.plan))).save(a.sheet)
    print(json.dumps(stats), file=sys.stderr)
    return 0


def contact_sheet(frames: np.ndarray, cols: int = 11, pad: int = 2) -> np.ndarray:
    """uint8 [N,H,W,3] -> one image with the frames in rows of `cols`."""
    n, h, w, _ = frames.shape
    rows = (n + cols - 1) // cols
    out = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for k in range(n):
        r, c = divmod(k, cols)
        out[pad + r * (h + pad) : pad + r * (h + pad) + h, pad + c * (w + pad) : pad + c * (w + pad) + w] = frames[k]
    return out


if __name__ == "__main__":
    raise SystemExit(main())
