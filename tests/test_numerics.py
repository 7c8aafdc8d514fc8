"""Numerical fidelity and stability: each equation against a closed form, the hard cases
forward and backward in every precision, and the guards of the training loop.

Precisions: fp32, bf16 autocast on the CPU, fp16 autocast on the CPU (where this PyTorch
supports it) and fp16 autocast on CUDA (where a GPU is present)."""
import math
import os

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import LEGO, needs_lego, tiny_config, write_scene


def _cpu_fp16_autocast():
    with torch.autocast("cpu", dtype=torch.float16):
        return torch.nn.functional.linear(torch.ones(1, 2), torch.ones(2, 2)).dtype == torch.float16


PRECISIONS = [pytest.param(("cpu", None), id="fp32"), pytest.param(("cpu", torch.bfloat16), id="cpu-bf16")]
if _cpu_fp16_autocast():
    PRECISIONS.append(pytest.param(("cpu", torch.float16), id="cpu-fp16"))
if torch.cuda.is_available():
    PRECISIONS.append(pytest.param(("cuda", torch.float16), id="cuda-fp16"))


def autocast(device, dtype):
    return ns.autocast(torch.device(device), dtype)


def logit(c):
    return np.log(c / (1.0 - c))


# ---------------------------------------------------------------- volume_render: closed forms
def slab_ray(sigma, t, colours, d):
    """raw, z_vals, rays_d for one ray through slabs [t_i, t_{i+1}) of density sigma_i and
    colour c_i, plus the closed form of Eq. 3 in float64."""
    sigma, t, colours, d = (np.asarray(a, dtype=np.float64) for a in (sigma, t, colours, d))
    length = np.diff(t) * np.linalg.norm(d)                   # world units
    tau = sigma[:-1] * length                                 # the last sample's density is 0
    T = np.exp(-np.concatenate([[0.0], np.cumsum(tau)]))      # T_i = exp(-sum_{j<i} sigma_j delta_j)
    weights = T * np.concatenate([1.0 - np.exp(-tau), [0.0]])
    raw = np.concatenate([logit(colours), sigma[:, None]], -1)
    ref = {"T": T, "weights": weights, "acc": 1.0 - np.exp(-tau.sum()), "rgb": weights @ colours,
           "depth": (weights * t).sum() / weights.sum()}
    return (torch.tensor(raw[None], dtype=torch.float32), torch.tensor(t[None], dtype=torch.float32),
            torch.tensor(d[None], dtype=torch.float32), ref)


SLABS = dict(sigma=[0.3, 2.0, 0.0, 5.0, 0.7, 0.0], t=[2.0, 2.4, 2.5, 3.1, 3.2, 4.0],
             colours=[[0.9, 0.1, 0.2], [0.2, 0.8, 0.3], [0.5, 0.5, 0.5], [0.1, 0.2, 0.9], [0.6, 0.6, 0.1],
                      [0.3, 0.3, 0.3]],
             d=[0.6, -1.2, 1.5])                              # |d| = 2.01: not a unit vector


def test_volume_render_matches_closed_form_for_slabs():
    raw, z, d, ref = slab_ray(**SLABS)
    rgb, depth, weights = ns.volume_render(raw, z, d, white_bkgd=False)
    np.testing.assert_allclose(weights[0].numpy(), ref["weights"], rtol=1e-5, atol=1e-7)
    alpha = 1.0 - np.exp(-np.array(SLABS["sigma"][:-1]) * np.diff(SLABS["t"]) * np.linalg.norm(SLABS["d"]))
    dense = alpha > 0
    np.testing.assert_allclose(weights[0, :-1].numpy()[dense] / alpha[dense], ref["T"][:-1][dense], rtol=1e-5)
    assert weights[0].sum().item() == pytest.approx(ref["acc"], rel=1e-6)            # 1 - exp(-sum sigma delta)
    np.testing.assert_allclose(rgb[0].numpy(), ref["rgb"], rtol=1e-5)
    assert depth.item() == pytest.approx(ref["depth"], rel=1e-6)


def test_white_background_composite():
    raw, z, d, ref = slab_ray(**SLABS)
    rgb, _, _ = ns.volume_render(raw, z, d, white_bkgd=True)
    np.testing.assert_allclose(rgb[0].numpy(), ref["rgb"] + (1.0 - ref["acc"]), rtol=1e-5)
    empty = raw.clone()
    empty[..., 3] = 0.0
    rgb, depth, w = ns.volume_render(empty, z, d, white_bkgd=True)
    assert torch.equal(rgb, torch.ones(1, 3)) and w.sum() == 0 and depth.item() == 0.0


def test_delta_is_in_world_units():
    """The same slabs along a ray twice as long per unit t hold twice the optical depth."""
    raw, z, d, _ = slab_ray(**SLABS)
    _, _, w1 = ns.volume_render(raw, z, d)
    _, _, w2 = ns.volume_render(raw, z, 2 * d)
    tau = (np.array(SLABS["sigma"][:-1]) * np.diff(SLABS["t"]) * np.linalg.norm(SLABS["d"])).sum()
    assert w1.sum().item() == pytest.approx(1 - math.exp(-tau), rel=1e-6)
    assert w2.sum().item() == pytest.approx(1 - math.exp(-2 * tau), rel=1e-6)


@pytest.mark.parametrize("scale", [1e-12, 1e-6, 1e6, 1e12])
def test_rescaled_rays_render_the_same(scale):
    """r(t) = o + t d is the same ray for (s d, t / s): the render may not change, the last
    interval included (it reaches to infinity for any |d|)."""
    sigma = [0.0, 0.5, 0.0, 0.0, 1.0]                         # the last sample is mildly dense
    t = [2.0, 2.5, 3.0, 4.0, 5.0]
    colours = [[0.2, 0.3, 0.4], [0.9, 0.1, 0.1], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.1, 0.9, 0.2]]
    raw, z, d, _ = slab_ray(sigma, t, colours, [0.0, 0.0, -1.0])
    rgb, _, w = ns.volume_render(raw, z, d)
    assert w.sum().item() == pytest.approx(1.0, abs=1e-6)    # the last sample takes all that is left
    rgb_s, _, w_s = ns.volume_render(raw, z / scale, d * scale)
    torch.testing.assert_close(w_s, w, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(rgb_s, rgb, rtol=1e-4, atol=1e-6)


def test_single_opaque_sample_takes_all_the_weight():
    sigma = [0.0, 0.0, 1e8, 0.0, 0.0]
    t = [2.0, 2.5, 3.0, 3.5, 4.0]
    colours = [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.1, 0.7, 0.3], [0.9, 0.9, 0.9], [0.5, 0.5, 0.5]]
    raw, z, d, _ = slab_ray(sigma, t, colours, [0.0, 1.0, 0.0])
    rgb, depth, w = ns.volume_render(raw, z, d, white_bkgd=True)
    assert torch.equal(w[0], torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]))
    torch.testing.assert_close(rgb[0], torch.tensor([0.1, 0.7, 0.3]))
    assert depth.item() == pytest.approx(3.0)


def test_volume_render_gradcheck_float64():
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(3, 6, 4, generator=g, dtype=torch.float64)
    raw[..., 3] = 0.2 + torch.rand(3, 6, generator=g, dtype=torch.float64)   # away from ReLU's kink
    z = 2.0 + torch.cumsum(0.1 + torch.rand(3, 6, generator=g, dtype=torch.float64), -1)
    d = torch.randn(3, 3, generator=g, dtype=torch.float64)
    args = tuple(x.requires_grad_() for x in (raw, z, d))
    assert torch.autograd.gradcheck(lambda *a: ns.volume_render(*a, white_bkgd=True), args)


# ---------------------------------------------------------------- volume_render: hard cases
def hard_ray(case):
    """(raw density per sample, z_vals, rays_d) of one hard case, 5 samples on 2 rays."""
    z = torch.tensor([2.0, 2.5, 3.0, 3.5, 4.0])
    d = torch.tensor([0.0, 0.6, -0.8])
    s = {"empty": [0.0] * 5, "negative": [-50.0] * 5, "dense_1e4": [1e4] * 5, "dense_1e8": [1e8] * 5,
         "one_opaque": [0.0, 0.0, 1e6, 0.0, 0.0], "only_last": [0.0, 0.0, 0.0, 0.0, 3.0]}.get(case)
    if case == "duplicate_z":
        s, z = [1.0, 1e4, 1e4, 2.0, 0.5], torch.tensor([2.0, 2.5, 2.5, 2.5, 4.0])
    elif case == "dense_1e8_duplicate_z":                     # fp16: inf density on a zero interval
        s, z = [0.0, 1e8, 1e8, 1e8, 0.0], torch.tensor([2.0, 2.5, 2.5, 3.0, 4.0])
    elif case == "short_d":
        s, d = [0.0, 3.0, 1e3, 0.0, 1.0], d * 1e-6
    elif case == "long_d":                                   # 1e4: fp16 holds up to 65504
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


HARD = ["empty", "negative", "dense_1e4", "dense_1e8", "one_opaque", "only_last", "duplicate_z",
        "dense_1e8_duplicate_z", "short_d", "long_d"]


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
    with autocast(device, dtype):
        rgb, depth, w = ns.volume_render(raw, z, d, white_bkgd=True)
    (rgb.sum() + depth.sum() + w.sum()).backward()
    for x in (rgb, depth, w, raw.grad):
        assert torch.isfinite(x).all(), (case, x)
    ref = quadrature_float64(raw, z, d, white_bkgd=True)
    for got, want in zip((rgb, depth, w), ref):
        torch.testing.assert_close(got.double().cpu(), want, rtol=1e-5, atol=1e-5)
    acc = w.sum(-1)
    expected_acc = {"empty": 0.0, "negative": 0.0}.get(case, 1.0)   # the others end opaque
    torch.testing.assert_close(acc.double().cpu(), torch.full((2,), expected_acc, dtype=torch.float64),
                               rtol=0, atol=1e-5)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_mixed_precision_render_agrees_with_fp32(precision):
    """One set of weights (random, scaled up so the scene has structure) rendered under each
    autocast against its fp32 render: PSNR > 40 dB for bf16, > 50 dB for fp16."""
    device, dtype = precision
    cfg = ns.Config(W=32, D=4, skip=1, L_pos=10, L_dir=4, N_coarse=16, N_fine=16)
    torch.manual_seed(0)
    model = ns.make_model(cfg).to(device)
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(2.0)
    cfg.chunk, cfg.sampler = 256, "uniform"
    camera = ns.Camera(12, 12, (15.0, 15.0), (6.0, 6.0))
    for theta in (30.0, 200.0):
        c2w = ns.pose_spherical(theta, -30.0, 4.0).to(device)
        ref, ref_depth, ref_acc = ns.render_image(model, camera, c2w, cfg, None)
        rgb, depth, acc = ns.render_image(model, camera, c2w, cfg, dtype)
        assert ref.std() > 0.05 and ref_acc.max() > 0.5          # a real image, not a constant
        if dtype is None:
            assert torch.equal(rgb, ref)
            continue
        assert ns.psnr(rgb, ref) > (40.0 if dtype == torch.bfloat16 else 50.0)
        torch.testing.assert_close(acc, ref_acc, rtol=0, atol=0.05)
        seen = ref_acc > 0.5                                     # depth means little where nothing is
        torch.testing.assert_close(depth[seen], ref_depth[seen], rtol=0, atol=0.05)


# ---------------------------------------------------------------- sample_pdf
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
    critical = 1.63 / math.sqrt(n)                             # 1% level
    assert ks_statistic(s, lambda x: np.interp(x, BINS, cdf)) < critical
    # the test has power: the uniform distribution on the same range is rejected
    assert ks_statistic(s, lambda x: (x - BINS[0]) / (BINS[-1] - BINS[0])) > 10 * critical


@pytest.mark.parametrize("precision", PRECISIONS)
def test_sample_pdf_hard_cases(precision):
    device, dtype = precision
    low = dtype or torch.float32
    B = 8
    bins = torch.linspace(2.0, 6.0, B + 1, device=device).expand(3, B + 1)
    with autocast(device, dtype):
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


# ---------------------------------------------------------------- positional encoding
def encoding_float64(x, L):
    x = np.asarray(x, dtype=np.float64)
    xf = x[..., None, :] * (2.0 ** np.arange(L))[:, None]
    return np.concatenate([x, np.stack([np.sin(xf), np.cos(xf)], -2).reshape(*x.shape[:-1], -1)], -1)


@pytest.mark.parametrize("precision", PRECISIONS)
def test_far_points_encoding_under_autocast_matches_fp32(precision):
    """|x| ~ 1e3 at L = 10: 2^9 x ~ 5e5. Under autocast the encoding is the fp32 one, and
    that is within 1e-6 of float64; the same product in bf16 is off by O(1)."""
    device, dtype = precision
    x = (torch.rand(500, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1) * 1e3
    ref = encoding_float64(x.numpy(), 10)
    fp32 = ns.positional_encoding(x.to(device), 10)
    assert np.abs(fp32.cpu().double().numpy() - ref).max() < 1e-6
    with autocast(device, dtype):
        enc = ns.positional_encoding(x.to(device), 10)
        # inputs already in low precision are encoded in fp32 too, not in their own dtype
        x_low = x.to(device, dtype or torch.float32)
        enc_low = ns.positional_encoding(x_low, 10)
    assert enc.dtype == enc_low.dtype == torch.float32
    assert torch.equal(enc, fp32)
    assert np.abs(enc_low.cpu().double().numpy() - encoding_float64(x_low.cpu().double().numpy(), 10)).max() < 1e-6
    bf16 = torch.sin(x.bfloat16() * 2.0 ** 9).double().numpy()
    assert np.abs(bf16 - ref[:, 3 + 6 * 9: 6 + 6 * 9]).max() > 0.5


# ---------------------------------------------------------------- cameras
def test_get_rays_is_a_pinhole():
    """Project each ray's point o + d back through a hand-written pinhole: it lands on its
    pixel's centre (i + 0.5, j + 0.5), with d at unit depth along the viewing axis."""
    H, W, focal, center = 3, 5, (4.0, 6.0), (2.2, 1.3)
    c2w = ns.pose_spherical(30.0, -40.0, 3.0)
    rays_o, rays_d = ns.get_rays(H, W, focal, c2w, center)
    R, o = c2w[:3, :3].double(), c2w[:3, 3].double()
    for j in range(H):
        for i in range(W):
            assert torch.equal(rays_o[j, i], c2w[:3, 3])
            x, y, z = (R.T @ (rays_o[j, i].double() + rays_d[j, i].double() - o)).tolist()
            assert z == pytest.approx(-1.0, abs=1e-6)
            assert center[0] + focal[0] * x / -z == pytest.approx(i + 0.5, abs=1e-5)
            assert center[1] - focal[1] * y / -z == pytest.approx(j + 0.5, abs=1e-5)


@pytest.mark.parametrize("theta, phi, radius", [(0.0, -30.0, 4.0), (-150.0, -80.0, 1.5), (75.0, 10.0, 4.031)])
def test_pose_spherical_looks_at_the_origin_from_its_radius(theta, phi, radius):
    c2w = ns.pose_spherical(theta, phi, radius).double()
    R, t = c2w[:3, :3], c2w[:3, 3]
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-6, rtol=0)
    assert torch.det(R).item() == pytest.approx(1.0, abs=1e-6)
    assert t.norm().item() == pytest.approx(radius, rel=1e-6)
    torch.testing.assert_close(-R[:, 2], -t / t.norm(), atol=1e-6, rtol=0)     # looks at the origin
    assert R[2, 0].item() == pytest.approx(0.0, abs=1e-6)                      # no roll: x stays level
    assert R[2, 1].item() > 0                                                  # and y points up
    assert math.degrees(math.asin(t[2] / radius)) == pytest.approx(-phi, abs=1e-4)   # elevation = -phi
    assert math.degrees(math.atan2(t[1], t[0])) % 360 == pytest.approx((90 - theta) % 360, abs=1e-4)


@needs_lego
def test_pose_spherical_reproduces_the_lego_test_cameras():
    import json
    with open(os.path.join(LEGO, "transforms_test.json")) as f:
        poses = torch.tensor([fr["transform_matrix"] for fr in json.load(f)["frames"]], dtype=torch.float64)
    for P in poses:
        t = P[:3, 3]
        r = t.norm().item()
        assert r == pytest.approx(4.0311, abs=1e-3)
        azimuth, elevation = math.degrees(math.atan2(t[1], t[0])), math.degrees(math.asin(t[2] / r))
        torch.testing.assert_close(ns.pose_spherical(90 - azimuth, -elevation, r).double(), P, atol=1e-5, rtol=0)


# ---------------------------------------------------------------- config errors at start-up
@pytest.mark.parametrize("field, kw", [
    ("near", dict(near=4.0, far=4.0)), ("near", dict(near=6.0, far=2.0)), ("near", dict(near=0.0)),
    ("N_coarse", dict(N_coarse=0)), ("N_coarse", dict(N_coarse=-4)), ("N_coarse", dict(N_coarse=2)),
    ("N_fine", dict(N_fine=0)), ("N_fine", dict(N_fine=-1)),
])
def test_bad_sampling_config_is_refused_before_anything_runs(tmp_path, field, kw):
    cfg = tiny_config(tmp_path / "no_scene", tmp_path / "out", **kw)
    with pytest.raises(ns.UserError, match=field):
        ns.train(cfg)
    assert not os.path.exists(tmp_path / "out")


def test_smallest_valid_sample_counts_render():
    cfg = ns.Config(W=8, D=2, skip=0, L_pos=2, L_dir=1, N_coarse=3, N_fine=1)
    ns.check_config(cfg)
    torch.manual_seed(0)
    m = ns.make_model(cfg)
    out = ns.render_rays(m["coarse"], m["fine"], ns.Segments(torch.zeros(4, 3), torch.randn(4, 3), 2.0, 6.0), 3, 1)
    assert torch.isfinite(out["rgb"]).all() and ((out["acc"] >= 0) & (out["acc"] <= 1 + 1e-6)).all()


# ---------------------------------------------------------------- training-level guards
def all_finite(state):
    if isinstance(state, dict):
        return all(all_finite(v) for v in state.values())
    return not torch.is_tensor(state) or not state.is_floating_point() or bool(torch.isfinite(state).all())


def poison_batches(monkeypatch, at):
    """Targets of the `at`-th training batch (1-based) are NaN: the loss of that step is."""
    calls = []
    sample = ns.sample_batch

    def poisoned(*a, **k):
        rays_o, rays_d, target = sample(*a, **k)
        calls.append(1)
        return rays_o, rays_d, target * float("nan") if len(calls) == at else target
    monkeypatch.setattr(ns, "sample_batch", poisoned)


def test_non_finite_loss_stops_at_its_iteration(tmp_path, monkeypatch):
    write_scene(tmp_path / "scene")
    poison_batches(monkeypatch, 4)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=10, i_save=2)
    with pytest.raises(ns.NonFiniteError, match=r"iteration 4: the loss is nan"):
        ns.train(cfg)
    run = tmp_path / "out" / "run"
    assert sorted(f for f in os.listdir(run) if f != "metrics.jsonl") == ["ckpt_000002.pt", "latest.pt"]
    latest = torch.load(run / "latest.pt", weights_only=True)
    assert latest["iter"] == 2 and all_finite(latest)


def test_non_finite_loss_message_on_the_command_line(tmp_path, monkeypatch, capsys):
    write_scene(tmp_path / "scene")
    poison_batches(monkeypatch, 3)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out")
    args = ["train"] + [a for k, v in vars(cfg).items() for a in (f"--{k}", str(v))]
    assert ns.main(args) == 1
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error" in line]   # the rest is the progress bar
    assert len(errors) == 1 and "Traceback" not in err, err
    assert errors[0].startswith("error: training stopped: iteration 3: the loss is nan") and "--lr" in errors[0]


def hook_gradients(monkeypatch, at):
    """Gradients of one weight are inf in the `at`-th backward pass (1-based), loss finite."""
    make = ns.make_model

    def make_model(cfg):
        model = make(cfg)
        calls = []

        def hook(g):
            calls.append(1)
            return g * float("inf") if len(calls) == at else g
        model["fine"].rgb_layer.weight.register_hook(hook)
        return model
    monkeypatch.setattr(ns, "make_model", make_model)


def test_non_finite_gradient_stops_at_its_iteration(tmp_path, monkeypatch):
    write_scene(tmp_path / "scene")
    hook_gradients(monkeypatch, 3)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=10, i_save=2)
    with pytest.raises(ns.NonFiniteError, match="iteration 3: non-finite gradients"):
        ns.train(cfg)
    assert torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)["iter"] == 2


@pytest.mark.skipif(not _cpu_fp16_autocast(), reason="this PyTorch has no fp16 autocast on the CPU")
def test_fp16_grad_scaler_skips_a_non_finite_gradient(tmp_path, monkeypatch):
    """With fp16 the documented choice is the GradScaler's: skip the step, lower the scale."""
    write_scene(tmp_path / "scene")
    hook_gradients(monkeypatch, 3)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=6, i_save=6, precision="fp16")
    ns.train(cfg)
    state = torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)
    assert state["iter"] == 6 and all_finite(state)
    assert state["scaler"]["scale"] < 2.0 ** 16                 # at least the poisoned step was skipped


def test_non_finite_weights_never_reach_a_checkpoint(tmp_path, monkeypatch):
    write_scene(tmp_path / "scene")
    update = ns.EMA.update

    def poisoned_update(self, model):
        update(self, model)
        if self.n == 4:                                         # after the 4th optimiser step
            with torch.no_grad():
                model["coarse"].sigma_layer.bias.fill_(float("nan"))
    monkeypatch.setattr(ns.EMA, "update", poisoned_update)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=10, i_save=2)
    with pytest.raises(ns.NonFiniteError, match="iteration 4: non-finite weights, checkpoint not written"):
        ns.train(cfg)
    run = tmp_path / "out" / "run"
    assert sorted(f for f in os.listdir(run) if f != "metrics.jsonl") == ["ckpt_000002.pt", "latest.pt"]
    assert all_finite(torch.load(run / "latest.pt", weights_only=True))


def grey_scene(root, n=4, H=8, W=8):
    """Opaque mid-grey images: predicting only the white background scores 6.05 dB."""
    write_scene(root, n=n, H=H, W=W)
    for split in ("train", "val", "test"):
        for k in range(n):
            imageio.imwrite(os.path.join(root, split, f"r_{k}.png"), np.full((H, W, 4), (128, 128, 128, 255), np.uint8))


def test_collapse_warning_fires_when_the_scene_is_empty(tmp_path, monkeypatch, capsys):
    grey_scene(tmp_path / "scene")
    make = ns.make_model

    def collapsed(cfg):                                         # density 0 everywhere: only background
        model = make(cfg)
        for net in model.values():
            torch.nn.init.constant_(net.sigma_layer.bias, -100.0)
        return model
    monkeypatch.setattr(ns, "make_model", collapsed)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=20, i_print=5, collapse_check=10, lr=1e-9)
    ns.train(cfg)
    out = capsys.readouterr().out
    warnings = [line for line in out.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "after 10 iterations" in warnings[0] and "collapsed" in warnings[0], out
    assert f"({-20 * math.log10(1 - 128 / 255):.2f} dB)" in warnings[0]


def test_no_collapse_warning_when_training_beats_the_background(tmp_path, capsys):
    grey_scene(tmp_path / "scene")
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=20, i_print=5, collapse_check=10, lr=5e-3)
    ns.train(cfg)
    out = capsys.readouterr().out
    assert "iter 000010" in out and "warning:" not in out, out


def test_precrop_samples_only_the_centre():
    N, H, W = 3, 6, 10
    j, i = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    images = torch.stack([torch.stack([j / H, i / W, torch.full((H, W), k / N)], -1) for k in range(N)]).float()
    poses = torch.stack([ns.pose_spherical(120.0 * k, -30.0, 4.0) for k in range(N)])
    views = ns.Views(images, torch.ones(N, H, W), poses, ns.Camera(H, W, (7.0, 7.0), (W / 2, H / 2)))
    torch.manual_seed(0)
    for frac, rows, cols in [(0.5, range(2, 4), range(3, 7)), (None, range(H), range(W))]:
        rays_o, rays_d, target = ns.sample_batch(views, 3000, torch.device("cpu"), frac)
        jj, ii, kk = (target[:, 0] * H).round().long(), (target[:, 1] * W).round().long(), (target[:, 2] * N).round().long()
        assert set(zip(jj.tolist(), ii.tolist())) == {(a, b) for a in rows for b in cols}
        for k in range(N):                                      # and each ray is its pixel's ray
            o, d = ns.get_rays(H, W, views.camera.focal, poses[k])
            m = kk == k
            torch.testing.assert_close(rays_d[m], d[jj[m], ii[m]])
            torch.testing.assert_close(rays_o[m], o[jj[m], ii[m]])


def test_train_precrops_the_first_iterations(tmp_path, monkeypatch):
    write_scene(tmp_path / "scene")
    crops = []
    sample = ns.sample_batch

    def recording(views, n, device, crop_frac=None):
        crops.append(crop_frac)
        return sample(views, n, device, crop_frac)
    monkeypatch.setattr(ns, "sample_batch", recording)
    ns.train(tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=8, precrop_iters=3, precrop_frac=0.5))
    assert crops == [0.5] * 3 + [None] * 5
