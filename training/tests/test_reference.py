import math

import numpy as np
import pytest
import torch

from cvp_train import reference as ref


def test_splitmix64_known_values():
    # canonical SplitMix64 outputs for state 0 (first output) and the stream derivation
    assert ref.splitmix64(0) == 0xE220A8397B1DCDAF
    assert ref.noise_seed(0, 0) == ref.splitmix64(0 ^ ref.splitmix64(0)) & (2**63 - 1)
    assert 0 <= ref.noise_seed(2**64 - 1, 12345) < 2**63


def test_noise_is_reproducible_and_per_stream():
    a = ref.draw_noise(7, 3, (2, 3))
    b = ref.draw_noise(7, 3, (2, 3))
    c = ref.draw_noise(7, 4, (2, 3))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    torch.manual_seed(ref.noise_seed(7, 3))
    assert torch.equal(a, torch.randn(2, 3))


def test_schedule_and_timesteps():
    ac = ref.alphas_cumprod(500)
    assert abs(ac[299] - 0.341) < 2e-3
    assert ac[499] < 1e-6
    assert ref.timesteps(500, 1) == [499]
    assert ref.timesteps(500, 2) == [499, 0]
    ts = ref.timesteps(500, 300)
    assert len(ts) == 300 and ts[0] == 499 and ts[-1] == 0
    assert all(a > b for a, b in zip(ts, ts[1:]))
    assert ref.timesteps(500, 500) == list(range(499, -1, -1))
    for k, t in enumerate(ref.timesteps(500, 7)):
        assert t == math.floor(499 * (6 - k) / 6 + 0.5)
    c = ref.step_coefs(ac, ref.timesteps(500, 10))
    assert c[-1].abar_prev == 1.0 and c[-1].sigma == 0.0


def test_sync_loss_matches_dense_system():
    n, T, d = 3, 3, 2
    torch.manual_seed(0)
    x = torch.randn(n, T, d)
    s, g = torch.randn(d), torch.randn(d)
    D = n * T * d
    A = [torch.zeros(d, D) for _ in range(n)]
    B = [torch.zeros(d, D) for _ in range(n)]
    for i in range(n):
        A[i][:, (i * T) * d : (i * T) * d + d] = torch.eye(d)
        B[i][:, (i * T + T - 1) * d : (i * T + T - 1) * d + d] = torch.eye(d)
    # Sigma^-1 with c_i = 1 (block tridiagonal), eta with start/goal
    S = torch.zeros(D, D)
    for i in range(n):
        S += A[i].T @ A[i] + B[i].T @ B[i]
        if i + 1 < n:
            S -= B[i].T @ A[i + 1] + A[i + 1].T @ B[i]
    eta = A[0].T @ s + B[n - 1].T @ g
    xg = x.clone().requires_grad_(True)
    dense = torch.linalg.vector_norm(S @ xg.reshape(-1) - eta)
    (dense_grad,) = torch.autograd.grad(dense, xg)
    ends = ref.end_frames(x)
    loss, ends_grad = ref.sync_loss(ref.chain_residuals(ends, ends, torch.stack([s, g]).flatten(1)))
    assert torch.allclose(loss.float(), dense.detach(), atol=1e-5)
    # the closed-form gradient, back on the factors, is the dense system's
    assert torch.allclose(ref.scatter_end_frames(ends_grad, x), dense_grad, atol=1e-5)


def test_split_merge():
    z = torch.arange(10.0).reshape(10, 1)
    x = ref.split(z, 3, 4)
    assert x.shape == (3, 4, 1)
    assert torch.equal(ref.merge(x), z)
    x2 = x.clone()
    x2[1, 0] += 2.0  # boundary copies differ: merged = mean
    assert ref.merge(x2)[3].item() == z[3].item() + 1.0


@pytest.mark.parametrize("method,mp", [("compositional", "sync_async"), ("compositional", "sync"), ("compositional", "async"), ("unguided", "sync_async"), ("diffcollage", "sync_async")])
def test_sampler_runs_deterministically(tiny_bundle, method, mp):
    b = ref.Bundle(tiny_bundle)
    C, h, w = b.latent_shape
    s, g = torch.randn(C, h, w), torch.randn(C, h, w)
    opt = ref.Options(method, mp, factors=3, sampling_steps=6, seed=11)
    o1 = ref.sample(b, s, g, opt)
    o2 = ref.sample(b, s, g, opt)
    L = 3 * (b.clip_frames - 1) + 1
    assert o1.plan.shape == (L, C, h, w)
    assert torch.equal(o1.plan, o2.plan)
    assert len(o1.progress) == 6
    o3 = ref.sample(b, s, g, ref.Options(method, mp, factors=3, sampling_steps=6, seed=12))
    assert not torch.equal(o1.plan, o3.plan)
    if method == "diffcollage":
        assert torch.equal(o1.plan[0], s) and torch.equal(o1.plan[-1], g)
    acts = b.actions(o1.plan)
    assert acts.shape == (L - 1, 8)
    assert np.all(acts >= b.action_min - 1e-6) and np.all(acts <= b.action_max + 1e-6)


def test_dsg_step_lies_on_sphere(tiny_bundle):
    """x_{t-1} - mu has norm r = sqrt(S) sigma on every guided step (checked via a 2-step run)."""
    b = ref.Bundle(tiny_bundle)
    C, h, w = b.latent_shape
    n, T = 2, b.clip_frames
    s, g = torch.randn(C, h, w), torch.randn(C, h, w)
    seed = 5
    ac = b.alphas_cumprod
    coefs = ref.step_coefs(ac, ref.timesteps(b.train_steps, 2))
    # first step by hand
    x = ref.split(ref.draw_noise(seed, 0, (n * (T - 1) + 1, C, h, w)), n, T)
    tt = torch.full((n,), coefs[0].t, dtype=torch.int64)
    with torch.no_grad():
        mu = ref.ddim_mean(x, b.ema(x, tt), coefs[0])
    # run the sampler for one step only by using K=2 and intercepting the progress callback
    seen = {}

    def cb(rec, x0):
        seen.setdefault("first", rec)

    out = ref.sample(b, s, g, ref.Options("compositional", "sync_async", n, 2, 0.6, 0.6, seed), cb)
    assert seen["first"]["step"] == 1
    r = math.sqrt(n * T * C * h * w) * coefs[0].sigma
    # reconstruct x_1 from a one-step run with K=2 is not exposed; check the sphere radius instead
    # through a direct re-implementation of the first step
    xg = x.clone().requires_grad_(True)
    x0 = b.ema(xg, tt)
    with torch.no_grad():
        x0h = b.online(x, tt)
    _, vjp = ref.guidance_loss(x0.detach(), x0h, s, g, "sync_async", 0.6)
    (grad,) = torch.autograd.grad((x0 * vjp).sum(), xg)
    eps = ref.draw_noise(seed, 1, (n, T, C, h, w))
    x1 = ref.dsg_step(mu, grad, eps, coefs[0].sigma, 0.6)
    assert abs(float((x1 - mu).norm()) - r) < 1e-5 * r
    # g_r = 1: the step is pure steepest descent.
    d = ref.dsg_step(mu, grad, eps, coefs[0].sigma, 1.0) - mu
    assert torch.allclose(d / d.norm(), -grad / grad.norm(), atol=1e-5)
    assert out.plan.shape[0] == n * (T - 1) + 1


def test_cli_roundtrip(tiny_bundle, tmp_path):
    import json

    b = ref.Bundle(tiny_bundle)
    C, h, w = b.latent_shape
    s = np.random.default_rng(0).standard_normal((C, h, w)).astype(np.float32)
    np.save(tmp_path / "s.npy", s)
    with open(tmp_path / "g.json", "w") as f:
        json.dump(ref.tensor_to_json(s * 0.5), f)
    rc = ref.main(["--bundle", tiny_bundle, "--start", str(tmp_path / "s.npy"), "--goal", str(tmp_path / "g.json"),
                   "--steps", "4", "--factors", "2", "--seed", "3", "--out", str(tmp_path / "p.npy"), "--json", str(tmp_path / "p.json")])
    assert rc == 0
    p = np.load(tmp_path / "p.npy")
    with open(tmp_path / "p.json") as f:
        js = json.load(f)
    assert list(p.shape) == js["latent_plan"]["shape"]
    np.testing.assert_allclose(np.asarray(js["latent_plan"]["data"], np.float32).reshape(p.shape), p)
    o = ref.sample(b, torch.from_numpy(s), torch.from_numpy(s * 0.5), ref.Options(factors=2, sampling_steps=4, seed=3))
    np.testing.assert_allclose(o.plan.numpy(), p)
    assert len(js["actions"]) == p.shape[0] - 1
