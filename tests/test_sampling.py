"""Sampling along rays: inverse-CDF sampling against its closed form and a KS test, its hard cases,
np.interp's twin, and hierarchical sampling in render_rays (the slice of the coarse weights, the
detach)."""

import math

import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import PRECISIONS, scene_config


def piecewise_cdf(bins, weights):
    """The CDF sample_pdf inverts, in float64: linear between bins, with the 1e-5 floor."""
    w = np.asarray(weights, dtype=np.float64) + 1e-5
    return np.concatenate([[0.0], np.cumsum(w) / w.sum()])


BINS = [2.0, 2.3, 2.35, 3.0, 4.2, 4.4, 6.0]


WEIGHTS = [0.1, 0.8, 0.05, 0.5, 0.0, 0.3]


def test_sample_pdf_deterministic_is_the_inverse_cdf():
    bins, w = torch.tensor([BINS]), torch.tensor([WEIGHTS])
    cdf = piecewise_cdf(BINS, WEIGHTS)
    s = ns.sample_pdf(bins, w, 33, det=True)
    np.testing.assert_allclose(s[0].numpy(), np.interp(np.linspace(0, 1, 33), cdf, BINS), atol=1e-5)
    u = torch.rand(1, 50, generator=torch.Generator().manual_seed(0))
    s = ns.sample_pdf(bins, w, 50, u=u)
    np.testing.assert_allclose(s[0].numpy(), np.interp(u[0].double().numpy(), cdf, BINS), atol=1e-5)
    # and the CDF at the sample gives back u
    np.testing.assert_allclose(np.interp(s[0].double().numpy(), BINS, cdf), u[0].numpy(), atol=1e-5)


def ks_statistic(x, cdf):
    """Kolmogorov-Smirnov distance between the empirical CDF of x and a CDF function."""
    x = np.sort(x)
    F = cdf(x)
    n = len(x)
    return max((np.arange(1, n + 1) / n - F).max(), (F - np.arange(n) / n).max())


def test_sample_pdf_random_passes_ks_test():
    torch.manual_seed(0)
    n = 20_000
    s = ns.sample_pdf(torch.tensor([BINS]), torch.tensor([WEIGHTS]), n)[0].double().numpy()
    assert s.min() >= BINS[0] and s.max() <= BINS[-1]
    cdf = piecewise_cdf(BINS, WEIGHTS)
    critical = 1.63 / math.sqrt(n)  # 1% level
    assert ks_statistic(s, lambda x: np.interp(x, BINS, cdf)) < critical
    # the test has power: the uniform distribution on the same range is rejected
    assert ks_statistic(s, lambda x: (x - BINS[0]) / (BINS[-1] - BINS[0])) > 10 * critical


@pytest.mark.parametrize("precision", PRECISIONS)
def test_sample_pdf_hard_cases(precision):
    device, dtype = precision
    low = dtype or torch.float32
    B = 8
    bins = torch.linspace(2.0, 6.0, B + 1, device=device).expand(3, B + 1)
    with ns.autocast(torch.device(device), dtype):
        # all-zero weights: the floor makes the PDF uniform
        s = ns.sample_pdf(bins, torch.zeros(3, B, device=device, dtype=low), 9, det=True)
        torch.testing.assert_close(s, torch.linspace(2.0, 6.0, 9, device=device).expand(3, 9), atol=1e-5, rtol=0)
        # one non-zero weight: every inner sample falls in its bin
        w = torch.zeros(3, B, device=device, dtype=low)
        w[:, 5] = 0.3
        s = ns.sample_pdf(bins, w, 64, det=True)
        assert ((s[:, 1:-1] >= 4.5) & (s[:, 1:-1] <= 5.0)).all()
        # u exactly 0 and 1 give the end points
        u = torch.tensor([[0.0, 1.0]], device=device).expand(3, 2)
        s = ns.sample_pdf(bins, w, 2, u=u)
        assert torch.equal(s, torch.tensor([[2.0, 6.0]], device=device).expand(3, 2))
        # N = 1
        s = ns.sample_pdf(bins, torch.rand(3, B, device=device).to(low), 1)
        assert s.shape == (3, 1) and ((s >= 2.0) & (s <= 6.0)).all()
        # random samples of peaked weights stay in range and finite
        w = torch.rand(3, B, device=device).to(low) ** 8
        s = ns.sample_pdf(bins, w, 1000)
        assert torch.isfinite(s).all() and ((s >= 2.0) & (s <= 6.0)).all()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_sample_pdf_non_finite_weights_are_a_clear_error(bad):
    w = torch.rand(2, 6)
    w[1, 3] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        ns.sample_pdf(torch.linspace(2, 6, 7).expand(2, 7), w, 16)


def test_interp_is_linear_on_each_segment_and_holds_the_ends():
    torch.manual_seed(0)
    xp = torch.cumsum(torch.rand(3, 9) * (torch.rand(3, 9) > 0.3), -1).double()  # with flat stretches
    fp = torch.cumsum(torch.rand(3, 9), -1).double()
    x = torch.rand(3, 50).double() * (xp[:, -1:] + 1.0) - 0.5  # beyond both ends too
    got = ns.interp(x, xp, fp)
    for r in range(3):
        for n in range(50):
            v, a, f = x[r, n].item(), xp[r].tolist(), fp[r].tolist()
            if v < a[0]:
                ref = f[0]
            elif v >= a[-1]:
                ref = f[-1]
            else:  # the segment a[i] <= v < a[i+1]; a flat stretch is never one
                i = max(k for k in range(8) if a[k] <= v < a[k + 1])
                ref = f[i] + (v - a[i]) / (a[i + 1] - a[i]) * (f[i + 1] - f[i])
            assert got[r, n].item() == pytest.approx(ref, abs=1e-12)
    # exactly on a flat stretch: its far end
    xp = torch.tensor([[0.0, 1.0, 1.0, 1.0, 2.0]])
    fp = torch.tensor([[0.0, 1.0, 5.0, 7.0, 8.0]])
    assert ns.interp(torch.tensor([[1.0]]), xp, fp).item() == 7.0


class Slab(torch.nn.Module):
    """Density 50 for t in [3.9, 4.1] along rays down -z from z = 6 (so t = 6 - z), else 0;
    white colour; a learnable scale so gradients have somewhere to go."""

    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.tensor(1.0))

    def forward(self, x, d):
        t = 6.0 - x[..., 2]
        sigma = torch.where((t > 3.9) & (t < 4.1), 50.0, 0.0) * self.scale
        return torch.cat([torch.full_like(x, 3.0) * self.scale, sigma[..., None]], -1)


def test_fine_samples_come_from_the_coarse_weights_of_the_inner_samples():
    """Deterministic coarse samples at t = 2, 2.5, ..., 6: only the one at t = 4 (index 4)
    has weight, so the PDF puts its mass in its own bin between the midpoints, [3.75, 4.25].
    The neighbouring slices of the coarse weights would put it one bin off."""
    rays_o, rays_d = torch.tensor([[0.0, 0.0, 6.0]]), torch.tensor([[0.0, 0.0, -1.0]])
    seen = []

    class Fine(Slab):
        def forward(self, x, d):
            seen.append(6.0 - x[..., 2].detach())
            return super().forward(x, d)

    out = ns.render_rays(Slab(), Fine(), ns.Segments(rays_o, rays_d, 2.0, 6.0), 9, 64, perturb=False)
    t = seen[0][0]
    coarse = torch.linspace(2.0, 6.0, 9)
    fine = t[~torch.isin(t, coarse)]
    assert len(fine) >= 60
    assert ((fine > 3.75) & (fine < 4.25)).float().mean() > 0.95
    assert out["depth"].item() == pytest.approx(4.0, abs=0.1)


def test_the_fine_loss_sends_no_gradient_to_the_coarse_network():
    """The samples' placement is detached: the fine colour depends on the coarse network only
    through where the fine samples are, and that path carries no gradient."""
    rays_o, rays_d = torch.tensor([[0.0, 0.0, 6.0]] * 4), torch.tensor([[0.0, 0.0, -1.0]] * 4)
    coarse, fine = Slab(), Slab()
    torch.manual_seed(0)
    out = ns.render_rays(coarse, fine, ns.Segments(rays_o, rays_d, 2.0, 6.0), 16, 32, perturb=True)
    out["rgb"].sum().backward()
    assert coarse.scale.grad is None or coarse.scale.grad == 0
    assert fine.scale.grad != 0
    out = ns.render_rays(coarse, fine, ns.Segments(rays_o, rays_d, 2.0, 6.0), 16, 32, perturb=True)
    out["rgb_c"].sum().backward()
    assert coarse.scale.grad != 0


class Fog(torch.nn.Module):
    """Density 0.5 for t in [2.5, 4.5] along rays down -z from z = 6, else 0; white colour."""

    def forward(self, x, d):
        t = 6.0 - x[..., 2]
        sigma = torch.where((t > 2.5) & (t < 4.5), 0.5, 0.0)
        return torch.cat([torch.full_like(x, 20.0), sigma[..., None]], -1)


def test_the_smallest_sample_counts_render_the_quadrature_of_their_samples():
    """N_coarse 3, N_fine 1, evenly spaced: the coarse samples at t = 2, 4, 6 see density at 4 over
    [4, 6] (acc 1 - e^-1); the one fine sample, from the inner coarse weight's bin [3, 5], lands at 3,
    and the fine network on all four, t = 2, 3, 4, 6, sees density over [3, 4] and [4, 6]:
    acc = 1 - e^-1.5, depth the weighted mean of 3 and 4. A fine pass on the fine sample alone (acc 1)
    or an inclusive transmittance fails."""
    ns.check_config(ns.Config(N_coarse=3, N_fine=1))
    rays_o, rays_d = torch.tensor([[0.0, 0.0, 6.0]]), torch.tensor([[0.0, 0.0, -1.0]])
    out = ns.render_rays(Fog(), Fog(), ns.Segments(rays_o, rays_d, 2.0, 6.0), 3, 1, perturb=False, white_bkgd=False)
    w3, w4 = 1 - math.exp(-0.5), math.exp(-0.5) * (1 - math.exp(-1.0))
    assert out["acc"].item() == pytest.approx(1 - math.exp(-1.5), rel=1e-5)
    assert out["depth"].item() == pytest.approx((3 * w3 + 4 * w4) / (w3 + w4), rel=1e-5)
    torch.testing.assert_close(out["rgb_c"], torch.full((1, 3), 1 - math.exp(-1.0)), rtol=1e-5, atol=1e-6)


def test_training_draws_a_stratified_sample_in_each_bin_and_rendering_takes_the_bin_edges():
    """Eq. 2: in training each coarse sample is uniform in its own bin of [near, far], a new draw every
    step; rendering takes the evenly spaced points. Training on the evenly spaced points alone (the
    same fixed depths at every step) fails."""
    seen = []

    class Recorder(torch.nn.Module):
        def forward(self, x, d):
            seen.append(6.0 - x[..., 2].detach())
            return torch.zeros(*x.shape[:-1], 4)

    rays_o, rays_d = torch.tensor([[0.0, 0.0, 6.0]] * 64), torch.tensor([[0.0, 0.0, -1.0]] * 64)
    cfg = scene_config(N_coarse=8, N_fine=4, sampler="uniform")
    torch.manual_seed(0)
    for training in (True, True, False):
        ns.render_batch(
            {"coarse": Recorder(), "fine": Recorder()},
            rays_o,
            rays_d,
            ns.unit(rays_d),
            ns.sampling(cfg),
            training=training,
        )
    first, second, rendered = seen[0], seen[2], seen[4]  # the coarse passes
    edges = torch.linspace(2.0, 6.0, 8)
    torch.testing.assert_close(rendered, edges.expand(64, 8))
    mids = torch.cat([edges[:1], 0.5 * (edges[1:] + edges[:-1]), edges[-1:]])
    assert ((first >= mids[:-1]) & (first <= mids[1:])).all()  # one sample in each bin
    assert (first - second).abs().min() > 0 and (first - edges).abs().mean() > 0.05  # drawn anew, not the edges


class Haze(torch.nn.Module):
    """Along rays down -z from z = 6: a smooth bump of density about t = 4 (t = 6 - z), its colour changing with t,
    so that where each sample falls shows in the render."""

    def forward(self, x, d):
        t = 6.0 - x[..., 2]
        sigma = 2.0 * torch.exp(-(((t - 4.0) / 0.4) ** 2))
        return torch.cat([torch.stack([t - 4.0, 4.0 - t, torch.zeros_like(t)], -1), sigma[..., None]], -1)


@pytest.mark.parametrize("perturb", [False, True])
def test_a_rays_own_sample_count_renders_as_a_run_of_that_many_samples(perturb):
    """counts: rays of 3, 5 and 8 coarse samples of N_coarse 8 (6, 10 and 16 fine of 16). Evenly spaced, each renders
    as the ray alone with its own N_coarse and N_fine (the coarse pass to 1e-6); the samples past a ray's count
    wait at far with weight 0. Random (training's), a ray's coarse samples lie one in each of its own bins."""
    R, N_coarse, N_fine = 3, 8, 16
    rays_o, rays_d = torch.tensor([[0.0, 0.0, 6.0]]).expand(R, 3), torch.tensor([[0.0, 0.0, -1.0]]).expand(R, 3)
    far, counts, seen = torch.full((R, 1), 6.0), torch.tensor([3.0, 5.0, 8.0]), []

    class Coarse(Haze):
        def forward(self, x, d):
            seen.append(6.0 - x[..., 2])
            return super().forward(x, d)

    torch.manual_seed(0)
    seg = ns.Segments(rays_o, rays_d, 2.0, far, s_end=far)  # the interval of the last sample ends at far
    out = ns.render_rays(Coarse(), Haze(), seg, N_coarse, N_fine, perturb=perturb, counts=counts)
    for i, (n, n_f) in enumerate([(3, 6), (5, 10), (8, 16)]):
        z, w, t = out["z_vals"][i], out["weights"][i], seen[0][i]
        waiting = N_coarse - n + N_fine - n_f
        assert (t[n:] == 6.0).all() and (t[: n - 1] < 6.0).all()
        assert (z[z.numel() - waiting :] == 6.0).all() and (w[w.numel() - waiting :] == 0).all()
        if perturb:
            edges = torch.linspace(2.0, 6.0, n)
            mids = torch.cat([edges[:1], 0.5 * (edges[1:] + edges[:-1]), edges[-1:]])
            assert ((t[:n] >= mids[:-1]) & (t[:n] <= mids[1:])).all() and (t[:n] != edges).all()
            assert (z[: n + n_f] < 6.0).all()  # its n coarse and n_f fine samples, all before far
            continue
        alone = ns.Segments(rays_o[i : i + 1], rays_d[i : i + 1], 2.0, far[i : i + 1], s_end=far[i : i + 1])
        ref = ns.render_rays(Haze(), Haze(), alone, n, n_f, perturb=False)
        torch.testing.assert_close(out["rgb_c"][i], ref["rgb_c"][0], atol=1e-6, rtol=0)
        torch.testing.assert_close(out["acc_c"][i], ref["acc_c"][0], atol=1e-6, rtol=0)
        torch.testing.assert_close(z[: n + n_f], ref["z_vals"][0], atol=2e-4, rtol=0)  # the PDF floor of the rest
        torch.testing.assert_close(out["rgb"][i], ref["rgb"][0], atol=2e-5, rtol=0)
        torch.testing.assert_close(out["acc"][i], ref["acc"][0], atol=5e-5, rtol=0)


def test_rays_at_the_full_count_render_as_without_counts_at_any_ratio_of_fine_to_coarse():
    """counts all N_coarse, 13 coarse and 7 fine (13 * (7 / 13) rounds above 7 in float32): every ray takes its 7
    fine samples, evenly spaced in u as without counts, and the renders agree."""
    rays_o, rays_d = torch.tensor([[0.0, 0.0, 6.0]]).expand(2, 3), torch.tensor([[0.0, 0.0, -1.0]]).expand(2, 3)
    far = torch.full((2, 1), 6.0)
    seg = ns.Segments(rays_o, rays_d, 2.0, far, s_end=far)
    full = ns.render_rays(Haze(), Haze(), seg, 13, 7, perturb=False, counts=torch.full((2,), 13.0))
    ref = ns.render_rays(Haze(), Haze(), seg, 13, 7, perturb=False)
    for k in ("z_vals", "rgb", "acc"):
        torch.testing.assert_close(full[k], ref[k], atol=1e-5, rtol=0)
