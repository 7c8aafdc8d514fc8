"""Volume rendering (Eq. 3): closed forms, the hard cases forward and backward in every precision,
the intervals the occupancy clock gives, and whole images under autocast."""

import math

import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import PRECISIONS, scene_config
from data import scenes
from data.blender import pose_spherical
from data.scenes import Camera


def render(raw, z, d, white_bkgd=False):
    """volume_render at samples z of rays o + t d, on their intervals in at least fp32 (as render_rays
    makes them)."""
    z32, d32 = (x.to(torch.promote_types(x.dtype, torch.float32)) for x in (z, d))
    return ns.volume_render(raw, z, ns.intervals(z32, d32), white_bkgd)


def logit(c):
    return np.log(c / (1.0 - c))


def slab_ray(sigma, t, colours, d):
    """raw, z_vals, rays_d for one ray through slabs [t_i, t_{i+1}) of density sigma_i and
    colour c_i, plus the closed form of Eq. 3 in float64."""
    sigma, t, colours, d = (np.asarray(a, dtype=np.float64) for a in (sigma, t, colours, d))
    length = np.diff(t) * np.linalg.norm(d)  # world units
    tau = sigma[:-1] * length  # the last sample's density is 0
    T = np.exp(-np.concatenate([[0.0], np.cumsum(tau)]))  # T_i = exp(-sum_{j<i} sigma_j delta_j)
    weights = T * np.concatenate([1.0 - np.exp(-tau), [0.0]])
    raw = np.concatenate([logit(colours), sigma[:, None]], -1)
    ref = {
        "T": T,
        "weights": weights,
        "acc": 1.0 - np.exp(-tau.sum()),
        "rgb": weights @ colours,
        "depth": (weights * t).sum() / weights.sum(),
    }
    return (
        torch.tensor(raw[None], dtype=torch.float32),
        torch.tensor(t[None], dtype=torch.float32),
        torch.tensor(d[None], dtype=torch.float32),
        ref,
    )


SLABS = dict(
    sigma=[0.3, 2.0, 0.0, 5.0, 0.7, 0.0],
    t=[2.0, 2.4, 2.5, 3.1, 3.2, 4.0],
    colours=[[0.9, 0.1, 0.2], [0.2, 0.8, 0.3], [0.5, 0.5, 0.5], [0.1, 0.2, 0.9], [0.6, 0.6, 0.1], [0.3, 0.3, 0.3]],
    d=[0.6, -1.2, 1.5],
)  # |d| = 2.01: not a unit vector


def test_volume_render_matches_closed_form_for_slabs():
    raw, z, d, ref = slab_ray(**SLABS)
    rgb, depth, weights = render(raw, z, d, white_bkgd=False)
    np.testing.assert_allclose(weights[0].numpy(), ref["weights"], rtol=1e-5, atol=1e-7)
    alpha = 1.0 - np.exp(-np.array(SLABS["sigma"][:-1]) * np.diff(SLABS["t"]) * np.linalg.norm(SLABS["d"]))
    dense = alpha > 0
    np.testing.assert_allclose(weights[0, :-1].numpy()[dense] / alpha[dense], ref["T"][:-1][dense], rtol=1e-5)
    assert weights[0].sum().item() == pytest.approx(ref["acc"], rel=1e-6)  # 1 - exp(-sum sigma delta)
    np.testing.assert_allclose(rgb[0].numpy(), ref["rgb"], rtol=1e-5)
    assert depth.item() == pytest.approx(ref["depth"], rel=1e-6)


def test_white_background_composite():
    raw, z, d, ref = slab_ray(**SLABS)
    rgb, _, _ = render(raw, z, d, white_bkgd=True)
    np.testing.assert_allclose(rgb[0].numpy(), ref["rgb"] + (1.0 - ref["acc"]), rtol=1e-5)
    empty = raw.clone()
    empty[..., 3] = 0.0
    rgb, depth, w = render(empty, z, d, white_bkgd=True)
    assert torch.equal(rgb, torch.ones(1, 3)) and w.sum() == 0 and depth.item() == 0.0


def test_delta_is_in_world_units():
    """The same slabs along a ray twice as long per unit t hold twice the optical depth."""
    raw, z, d, _ = slab_ray(**SLABS)
    _, _, w1 = render(raw, z, d)
    _, _, w2 = render(raw, z, 2 * d)
    tau = (np.array(SLABS["sigma"][:-1]) * np.diff(SLABS["t"]) * np.linalg.norm(SLABS["d"])).sum()
    assert w1.sum().item() == pytest.approx(1 - math.exp(-tau), rel=1e-6)
    assert w2.sum().item() == pytest.approx(1 - math.exp(-2 * tau), rel=1e-6)


@pytest.mark.parametrize("scale", [1e-12, 1e-6, 1e6, 1e12])
def test_rescaled_rays_render_the_same(scale):
    """r(t) = o + t d is the same ray for (s d, t / s): the render may not change, the last
    interval included (it reaches to infinity for any |d|)."""
    sigma = [0.0, 0.5, 0.0, 0.0, 1.0]  # the last sample is mildly dense
    t = [2.0, 2.5, 3.0, 4.0, 5.0]
    colours = [[0.2, 0.3, 0.4], [0.9, 0.1, 0.1], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.1, 0.9, 0.2]]
    raw, z, d, _ = slab_ray(sigma, t, colours, [0.0, 0.0, -1.0])
    rgb, _, w = render(raw, z, d)
    assert w.sum().item() == pytest.approx(1.0, abs=1e-6)  # the last sample takes all that is left
    rgb_s, _, w_s = render(raw, z / scale, d * scale)
    torch.testing.assert_close(w_s, w, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(rgb_s, rgb, rtol=1e-4, atol=1e-6)


def test_single_opaque_sample_takes_all_the_weight():
    sigma = [0.0, 0.0, 1e8, 0.0, 0.0]
    t = [2.0, 2.5, 3.0, 3.5, 4.0]
    colours = [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.1, 0.7, 0.3], [0.9, 0.9, 0.9], [0.5, 0.5, 0.5]]
    raw, z, d, _ = slab_ray(sigma, t, colours, [0.0, 1.0, 0.0])
    rgb, depth, w = render(raw, z, d, white_bkgd=True)
    assert torch.equal(w[0], torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]))
    torch.testing.assert_close(rgb[0], torch.tensor([0.1, 0.7, 0.3]))
    assert depth.item() == pytest.approx(3.0)


def test_volume_render_gradcheck_float64():
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(3, 6, 4, generator=g, dtype=torch.float64)
    raw[..., 3] = 0.2 + torch.rand(3, 6, generator=g, dtype=torch.float64)  # away from ReLU's kink
    z = 2.0 + torch.cumsum(0.1 + torch.rand(3, 6, generator=g, dtype=torch.float64), -1)
    d = torch.randn(3, 3, generator=g, dtype=torch.float64)
    args = tuple(x.requires_grad_() for x in (raw, z, d))
    assert torch.autograd.gradcheck(lambda *a: render(*a, white_bkgd=True), args)


def hard_ray(case):
    """(raw density per sample, z_vals, rays_d) of one hard case, 5 samples on 2 rays."""
    z = torch.tensor([2.0, 2.5, 3.0, 3.5, 4.0])
    d = torch.tensor([0.0, 0.6, -0.8])
    s = {
        "empty": [0.0] * 5,
        "negative": [-50.0] * 5,
        "dense_1e4": [1e4] * 5,
        "dense_1e8": [1e8] * 5,
        "one_opaque": [0.0, 0.0, 1e6, 0.0, 0.0],
        "only_last": [0.0, 0.0, 0.0, 0.0, 3.0],
    }.get(case)
    if case == "duplicate_z":
        s, z = [1.0, 1e4, 1e4, 2.0, 0.5], torch.tensor([2.0, 2.5, 2.5, 2.5, 4.0])
    elif case == "dense_1e8_duplicate_z":  # fp16: inf density on a zero interval
        s, z = [0.0, 1e8, 1e8, 1e8, 0.0], torch.tensor([2.0, 2.5, 2.5, 3.0, 4.0])
    elif case == "short_d":
        s, d = [0.0, 3.0, 1e3, 0.0, 1.0], d * 1e-6
    elif case == "long_d":  # 1e4: fp16 holds up to 65504
        s, d = [0.0, 3.0, 1e3, 0.0, 1.0], d * 1e4
    return torch.tensor(s).expand(2, 5), z.expand(2, 5), d.expand(2, 3)


def quadrature_float64(raw, z, d, white_bkgd):
    """Eq. 3's quadrature written out sample by sample in float64, with the conventions the
    renderer documents (the last interval 1e10 long, density ReLU(raw) capped at 1e10) and
    T_i as the running product of (1 - alpha_j): the reference the renderer is held to."""
    raw, z, d = (x.detach().cpu().double().numpy() for x in (raw, z, d))
    R, N = z.shape
    rgb, depth, weights = np.zeros((R, 3)), np.zeros(R), np.zeros((R, N))
    for r in range(R):
        T = 1.0
        for i in range(N):
            delta = max(z[r, i + 1] - z[r, i], 0.0) * np.linalg.norm(d[r]) if i + 1 < N else 1e10
            alpha = 1.0 - math.exp(-min(max(raw[r, i, 3], 0.0), 1e10) * delta)
            weights[r, i] = T * alpha
            T *= 1.0 - alpha
        acc = weights[r].sum()
        rgb[r] = weights[r] @ (1.0 / (1.0 + np.exp(-raw[r, :, :3]))) + (1.0 - acc) * white_bkgd
        depth[r] = (weights[r] * z[r]).sum() / max(acc, 1e-10)
    return tuple(torch.from_numpy(x) for x in (rgb, depth, weights))


HARD = [
    "empty",
    "negative",
    "dense_1e4",
    "dense_1e8",
    "one_opaque",
    "only_last",
    "duplicate_z",
    "dense_1e8_duplicate_z",
    "short_d",
    "long_d",
]


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("case", HARD)
def test_volume_render_hard_cases_finite_and_exact(case, precision):
    """Every input in the autocast dtype (the network's output is; z and d are the worst
    case): outputs and gradients are finite, and equal a float64 quadrature of the same
    (rounded) inputs written independently, because the rendering always runs in fp32."""
    device, dtype = precision
    sigma, z, d = hard_ray(case)
    g = torch.Generator().manual_seed(1)
    raw = torch.cat([torch.randn(2, 5, 3, generator=g), sigma[..., None]], -1)
    low = dtype or torch.float32
    raw, z, d = (x.to(device, low) for x in (raw, z, d))
    raw.requires_grad_()
    with ns.autocast(torch.device(device), dtype):
        rgb, depth, w = render(raw, z, d, white_bkgd=True)
    (rgb.sum() + depth.sum() + w.sum()).backward()
    for x in (rgb, depth, w, raw.grad):
        assert torch.isfinite(x).all(), (case, x)
    ref = quadrature_float64(raw, z, d, white_bkgd=True)
    for got, want in zip((rgb, depth, w), ref):
        torch.testing.assert_close(got.double().cpu(), want, rtol=1e-5, atol=1e-5)
    acc = w.sum(-1)
    expected_acc = {"empty": 0.0, "negative": 0.0}.get(case, 1.0)  # the others end opaque
    torch.testing.assert_close(
        acc.double().cpu(), torch.full((2,), expected_acc, dtype=torch.float64), rtol=0, atol=1e-5
    )


def test_intervals_end_at_a_given_point_instead_of_infinity():
    z = torch.tensor([[0.0, 0.5, 1.5]])
    d = torch.tensor([[0.0, 2.0, 0.0]])
    torch.testing.assert_close(ns.intervals(z, d, end=torch.tensor([[2.0]])), torch.tensor([[1.0, 2.0, 1.0]]))
    assert ns.intervals(z, d)[0, -1] == ns.DELTA_INF


def test_intervals_of_half_precision_samples_keep_the_infinite_last_one():
    """fp16 samples and directions (a caller's autocast): the deltas in fp32, the sentinel 1e10 beyond fp16's 65504."""
    z, d = torch.tensor([[0.0, 0.5, 1.5]]), torch.tensor([[0.0, 2.0, 0.0]])
    delta = ns.intervals(z.half(), d.half())
    assert delta.dtype == torch.float32 and delta[0, -1] == ns.DELTA_INF
    torch.testing.assert_close(delta[:, :2], torch.tensor([[1.0, 2.0]]))


def test_volume_render_skips_the_gaps_between_given_intervals():
    """Two dense samples with empty space between them: rendering them with the intervals
    the occupancy clock gives (the gap left out) equals rendering them side by side."""
    raw = torch.tensor([[[2.0, -1.0, 0.0, 3.0], [0.0, 1.0, -2.0, 5.0], [0.0, 0.0, 0.0, 0.0]]])
    d = torch.tensor([[0.0, 0.0, -2.0]])
    side_by_side = torch.tensor([[2.0, 2.1, 2.3]])
    gap = torch.tensor([[2.0, 3.5, 3.7]])  # the second sample 1.4 further, behind empty space
    delta = torch.tensor([[0.1, 0.2, 0.0]]) * 2.0  # occupied length after each sample, world units
    contiguous = ns.intervals(side_by_side, d, end=torch.tensor([[2.3]]))
    ref = ns.volume_render(raw, side_by_side, contiguous, white_bkgd=True)
    got = ns.volume_render(raw, gap, delta, white_bkgd=True)
    torch.testing.assert_close(got[0], ref[0])
    torch.testing.assert_close(got[2], ref[2])
    # the depth is still where the samples are
    assert got[1].item() == pytest.approx(((ref[2] * gap).sum() / ref[2].sum()).item())
    # and without the given intervals the gap would count as dense: a different colour
    assert not torch.allclose(render(raw, gap, d, white_bkgd=True)[0], ref[0], atol=1e-3)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_mixed_precision_render_agrees_with_fp32(precision):
    """One set of weights (PyTorch's random ones, scaled up so the scene has structure) rendered under each
    autocast against its fp32 render: PSNR > 40 dB for bf16, > 50 dB for fp16."""
    device, dtype = precision
    cfg = scene_config(W=32, D=4, skip=1, L_pos=10, L_dir=4, N_coarse=16, N_fine=16)
    model = ns.make_model(cfg)
    torch.manual_seed(0)
    with torch.no_grad():  # PyTorch's own initial weights, on which the thresholds were set
        for m in model.modules():
            if isinstance(m, torch.nn.Linear):
                m.reset_parameters()
        for p in model.parameters():
            p.mul_(2.0)
    model = model.to(device)
    cfg.chunk, cfg.sampler = 256, "uniform"
    camera = Camera(12, 12, (15.0, 15.0), (6.0, 6.0))
    for theta in (30.0, 200.0):
        c2w = pose_spherical(theta, -30.0, 4.0).to(device)
        ref, ref_depth, ref_acc = ns.render_image(model, camera, c2w, cfg, None)
        rgb, depth, acc = ns.render_image(model, camera, c2w, cfg, dtype)
        assert ref.std() > 0.05 and ref_acc.max() > 0.5  # a real image, not a constant
        if dtype is None:
            assert torch.equal(rgb, ref)
            continue
        assert ns.psnr(rgb, ref) > (40.0 if dtype == torch.bfloat16 else 50.0)
        torch.testing.assert_close(acc, ref_acc, rtol=0, atol=0.05)
        seen = ref_acc > 0.5  # depth means little where nothing is
        torch.testing.assert_close(depth[seen], ref_depth[seen], rtol=0, atol=0.05)


# ----------------------------------------------------------------------------- depth maps
@pytest.mark.parametrize("space, near, far", [("box", 2.0, 6.0), ("ndc", 0.0, 1.0)])
def test_depth_maps_are_finite_monotone_in_depth_and_white_where_no_ray_hit(space, near, far):
    """Disparity falls with depth (strictly within [near, far], held at the ends beyond them), turbo
    tells 64 levels apart, and a ray whose acc is below NO_HIT is white, a colour no hit takes."""
    depth = torch.cat([torch.zeros(1), torch.linspace(0.0, 1.5 * far, 999)])  # 0: what a ray that hit nothing says
    x = scenes.disparity(depth, space, near, far)
    assert torch.isfinite(x).all() and (x[1:] <= x[:-1]).all()
    inside = (depth[1:] > near) & (depth[1:] < far) & (depth[:-1] > near)
    assert (x[1:][inside] < x[:-1][inside]).all() and inside.sum() > 400
    assert (x[depth <= max(near, 1e-3 * far)] - 1).abs().max() < 1e-6 and (x[depth >= far] == 0).all()
    acc = torch.rand(1000, generator=torch.Generator().manual_seed(0))
    rgb = scenes.depth_map(depth[None], acc[None], space, near, far)[0]
    hit = acc >= scenes.NO_HIT
    assert 0 < (~hit).sum() < 200 and torch.equal(rgb[~hit], torch.ones(int((~hit).sum()), 3))
    assert torch.isfinite(rgb).all() and (rgb[hit].min(-1).values < 0.5).all()  # far from white
    levels = scenes.depth_map(torch.linspace(near + 0.01, far - 0.01, 64)[None], torch.ones(1, 64), space, near, far)[0]
    gaps = (levels[:, None] - levels[None]).abs().amax(-1) + 9 * torch.eye(64)
    assert gaps.min() > 2 / 255  # distinct colours in an 8-bit image
    assert levels[0, 0] > levels[0, 1:].max() and levels[-1].max() < 0.6  # near red, far dark
