"""HATNA (kernel taps, profile, gain, train = test) and our DDIM against hand values and diffusers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipelines.planner.ddim import DDIM, truncated_timesteps
from pipelines.planner.hatna import HATNA, gaussian_taps, horizon_profile


def test_gaussian_taps_sigma_1_size_5_hand_values():
    e2, e05 = math.exp(-2.0), math.exp(-0.5)
    z = 1 + 2 * e05 + 2 * e2
    want = [e2 / z, e05 / z, 1 / z, e05 / z, e2 / z]           # 0.0545, 0.2442, 0.4026, 0.2442, 0.0545
    np.testing.assert_allclose(gaussian_taps(5, 1.0).numpy(), want, rtol=1e-6)
    assert abs(float(gaussian_taps(5, 1.0).sum()) - 1.0) < 1e-6


def test_profile_alpha_1_and_alpha_half():
    np.testing.assert_allclose(horizon_profile(8, 1.0, 1e-6).numpy(), [i / 7 + 1e-6 for i in range(8)], rtol=1e-6)
    np.testing.assert_allclose(horizon_profile(8, 0.5, 1e-6).numpy(), [(i / 7 + 1e-6) ** 0.5 for i in range(8)],
                               rtol=1e-6)


def test_smoothing_of_a_delta_and_replicate_ends():
    h = HATNA(8, learnable_gain=False)
    eps = torch.zeros(1, 1, 8, 2)
    eps[0, 0, 4, 0] = 1.0
    s = h.smooth(eps)[0, 0, :, 0]
    g = gaussian_taps(5, 1.0)
    np.testing.assert_allclose(s[2:7].numpy(), g.numpy(), rtol=1e-6)          # the delta spreads into the taps
    assert float(s[:2].abs().sum()) == 0 and float(h.smooth(eps)[0, 0, :, 1].abs().sum()) == 0
    ones = torch.ones(3, 4, 8, 2)                                              # constants survive (sum g = 1, replicate)
    np.testing.assert_allclose(h.smooth(ones).numpy(), 1.0, rtol=1e-6)
    edge = torch.zeros(1, 1, 8, 1)
    edge[0, 0, 0, 0] = 1.0                                                     # replicate padding at i = 0
    assert abs(float(h.smooth(edge)[0, 0, 0, 0]) - float(g[0] + g[1] + g[2])) < 1e-6


def test_gain_scales_each_waypoint_and_train_equals_eval():
    h = HATNA(8)
    with torch.no_grad():
        h.log_gain.copy_(torch.log(torch.arange(1, 9, dtype=torch.float32)))
    eps = torch.randn(2, 3, 8, 2, generator=torch.Generator().manual_seed(0))
    want = h.smooth(eps) * (horizon_profile(8, 1.0, 1e-6) * torch.arange(1, 9))[:, None]
    h.train()
    a = h(eps)
    h.eval()
    b = h(eps)
    torch.testing.assert_close(a, want)
    torch.testing.assert_close(a, b)
    assert float(a.detach()[..., 0, :].abs().max()) < 1e-5                              # 0-based i: no noise at 0.5 s
    a.sum().backward()
    assert h.log_gain.grad is not None and h.log_gain.grad.abs().sum() > 0


def test_ddim_schedule_hand_values():
    d = DDIM()
    ab = d.alphas_cumprod
    betas = torch.linspace(1e-4 ** 0.5, 0.02 ** 0.5, 1000, dtype=torch.float64) ** 2
    assert abs(float(ab[0]) - (1 - 1e-4)) < 1e-7
    assert abs(float(ab[8]) - float(torch.prod(1 - betas[:9]))) < 1e-6
    assert abs(float(ab[8]) - 0.99900) < 2e-5 and abs(float(ab[49]) - 0.99112) < 2e-5      # models.md 2.2
    x0, eps = torch.tensor([[0.5, -0.2]]), torch.tensor([[1.0, 2.0]])
    xt = d.add_noise(x0, eps, torch.tensor([8]))
    torch.testing.assert_close(xt, ab[8].sqrt() * x0 + (1 - ab[8]).sqrt() * eps)
    # a perfect x0 prediction recovers x0 at the end of the chain and is a fixed point in between
    torch.testing.assert_close(d.step(x0, 8, xt, -1), x0)
    x4 = d.step(x0, 8, xt, 4)
    torch.testing.assert_close(x4, d.add_noise(x0, eps, torch.tensor([4])), rtol=1e-5, atol=1e-6)


def test_truncated_timesteps():
    assert truncated_timesteps(8, 2) == [8, 4]
    assert truncated_timesteps(8, 1) == [8]
    assert truncated_timesteps(10, 4) == [10, 8, 5, 2]


def test_ddim_matches_diffusers_step_by_step():
    diffusers = pytest.importorskip("diffusers")
    ref = diffusers.DDIMScheduler(num_train_timesteps=1000, beta_schedule="scaled_linear", prediction_type="sample")
    ours = DDIM()
    np.testing.assert_allclose(ours.alphas_cumprod.numpy(), ref.alphas_cumprod.numpy(), rtol=1e-6)
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand(2, 16, 8, 2, generator=g) * 2.4 - 1.2      # also outside [-1, 1]: clip_sample must agree
    for n_steps in (10, 50):
        ref.set_timesteps(n_steps)
        x_ref = x_ours = torch.randn(2, 16, 8, 2, generator=g)
        for t in ref.timesteps:
            pred = x0 + 0.05 * torch.randn(x0.shape, generator=g)
            prev = int(t) - 1000 // n_steps
            x_ref = ref.step(pred, t, x_ref).prev_sample
            x_ours = ours.step(pred, int(t), x_ours, prev)
            torch.testing.assert_close(x_ours, x_ref, rtol=1e-5, atol=1e-5)
        noise = torch.randn(x0.shape, generator=g)
        t = torch.randint(0, 50, (2,), generator=g)
        torch.testing.assert_close(ours.add_noise(x0, noise, t), ref.add_noise(x0, noise, t), rtol=1e-5, atol=1e-5)
