"""PSNR and SSIM: closed forms, and SSIM against an independent float64 implementation."""

import math

import numpy as np
import pytest
import torch

import nerf_single as ns


def test_psnr_and_ssim_values():
    a = torch.full((16, 16, 3), 0.25)
    b = torch.full((16, 16, 3), 0.75)
    assert ns.psnr(a, b) == pytest.approx(-10 * math.log10(0.25))
    x = torch.rand(20, 20, 3, generator=torch.Generator().manual_seed(0))
    assert ns.ssim(x, x) == pytest.approx(1.0, abs=1e-5)
    # constant images: variances vanish and SSIM is the luminance term alone
    c1 = 0.01**2
    assert ns.ssim(a, b) == pytest.approx((2 * 0.25 * 0.75 + c1) / (0.25**2 + 0.75**2 + c1), rel=1e-5)
    y = (x + 0.1 * torch.randn(20, 20, 3, generator=torch.Generator().manual_seed(1))).clamp(0, 1)
    assert ns.ssim(x, y) == pytest.approx(ns.ssim(y, x), rel=1e-5)


def test_ssim_of_an_image_and_its_contrast_doubled_is_the_closed_form():
    """On an 11x11 image (one window), y = 2 (x - mu) + mu has mu_y = mu, sigma_y = 2 sigma and cov =
    2 sigma^2: SSIM = (4 sigma^2 + C2) / (5 sigma^2 + C2), mu and sigma weighted by the Gaussian window
    of sigma 1.5. A wrong K2 (0.3 for 0.03), or a box window, fails."""
    x = 0.5 + 0.05 * torch.randn(11, 11, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    g = np.exp(-((np.arange(11) - 5) ** 2) / (2 * 1.5**2))
    w = torch.from_numpy(np.outer(g, g) / np.outer(g, g).sum())[..., None]
    mu = (w * x).sum((0, 1))
    var = (w * (x - mu) ** 2).sum((0, 1))
    y = 2 * (x - mu) + mu
    c2 = 0.03**2
    assert ns.ssim(x.float(), y.float()) == pytest.approx(((4 * var + c2) / (5 * var + c2)).mean().item(), rel=1e-4)


def ssim_float64(x, y, sigma=1.5, size=11):
    """SSIM written from Wang et al. (2004) with numpy loops: Gaussian-weighted means,
    variances and covariance over every valid 11x11 window, per channel, then the mean."""
    half = size // 2
    g = np.exp(-((np.arange(size) - half) ** 2) / (2 * sigma**2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = 0.01**2, 0.03**2
    vals = []
    for c in range(x.shape[2]):
        for i in range(x.shape[0] - size + 1):
            for j in range(x.shape[1] - size + 1):
                a, b = x[i : i + size, j : j + size, c], y[i : i + size, j : j + size, c]
                ma, mb = (w * a).sum(), (w * b).sum()
                va, vb = (w * (a - ma) ** 2).sum(), (w * (b - mb) ** 2).sum()
                cov = (w * (a - ma) * (b - mb)).sum()
                vals.append((2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))
    return float(np.mean(vals))


def test_ssim_matches_an_independent_float64_implementation():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:24, 0:20]
    smooth = np.stack([0.5 + 0.4 * np.sin(xx / 3.0 + k) * np.cos(yy / 4.0) for k in range(3)], -1)
    noisy = np.clip(smooth + 0.1 * rng.standard_normal(smooth.shape), 0, 1)
    got = ns.ssim(torch.tensor(noisy, dtype=torch.float32), torch.tensor(smooth, dtype=torch.float32))
    x32, y32 = (torch.tensor(a, dtype=torch.float32).double().numpy() for a in (noisy, smooth))
    want = ssim_float64(x32, y32)
    assert got == pytest.approx(want, abs=1e-9)
    # the check has power: another window width moves SSIM far beyond the tolerance
    assert abs(ssim_float64(x32, y32, sigma=1.0) - want) > 1e-3
    assert abs(ssim_float64(x32, y32, sigma=2.0) - want) > 1e-3
