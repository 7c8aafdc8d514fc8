"""The paper's model and training step, each property checked where a plausible mistake would
break it: the MLP's wiring (skip connection, view-independent density, the W/2 view branch),
hierarchical sampling (the slice of the coarse weights, the detach), the two-term loss, the
learning rate the optimiser really uses, the EMA's warm-up, and SSIM against an independent
implementation."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nerf_single as ns
from conftest import tiny_config, write_scene


def small_net(**kw):
    torch.manual_seed(0)
    cfg = ns.Config(**{**dict(W=32, D=4, skip=1, L_pos=3, L_dir=2), **kw})
    return ns.NeRF(cfg, cfg.W), cfg


def inputs_of(layer, run):
    """The input tensor `layer` receives while run() executes."""
    seen = []
    hook = layer.register_forward_pre_hook(lambda m, a: seen.append(a[0].detach()))
    run()
    hook.remove()
    return seen[0]


# ---------------------------------------------------------------- the MLP
@pytest.mark.parametrize("skip", [0, 1, 2])
def test_the_layer_after_skip_sees_its_input_and_gamma_x(skip):
    net, cfg = small_net(skip=skip)
    x, d = torch.randn(5, 3), F.normalize(torch.randn(5, 3), dim=-1)
    gamma = ns.positional_encoding(x, cfg.L_pos)
    after_skip = inputs_of(net.pts_layers[skip + 1], lambda: net(x, d))
    assert after_skip.shape == (5, cfg.W + gamma.shape[-1])
    torch.testing.assert_close(after_skip[:, cfg.W:], gamma)
    # and the first W columns are layer `skip`'s activations, recomputed by hand
    h = gamma
    for layer in net.pts_layers[:skip + 1]:
        h = F.relu(layer(h))
    torch.testing.assert_close(after_skip[:, :cfg.W], h)
    # every other layer sees W inputs only
    for i, layer in enumerate(net.pts_layers[1:], 1):
        assert layer.in_features == cfg.W + (gamma.shape[-1] if i == skip + 1 else 0)


def test_density_does_not_depend_on_the_view_and_colour_does():
    net, cfg = small_net()
    with torch.no_grad():                          # large weights: a colour far from its mean
        for p in net.parameters():
            p.mul_(3.0)
    x = torch.randn(64, 3)
    d1, d2 = F.normalize(torch.randn(64, 3), dim=-1), F.normalize(torch.randn(64, 3), dim=-1)
    a, b = net(x, d1), net(x, d2)
    assert torch.equal(a[..., 3], b[..., 3])
    torch.testing.assert_close(a[..., 3], net.density(x))
    assert (a[..., :3] - b[..., :3]).abs().max() > 1e-2


def test_the_view_branch_is_w_over_2_wide_and_reads_gamma_d():
    net, cfg = small_net(W=48)
    x, d = torch.randn(7, 3), F.normalize(torch.randn(7, 3), dim=-1)
    gamma_d = ns.positional_encoding(d, cfg.L_dir)
    assert (net.dir_layer.out_features, net.rgb_layer.in_features) == (24, 24)
    seen = inputs_of(net.dir_layer, lambda: net(x, d))
    assert seen.shape == (7, cfg.W + gamma_d.shape[-1])
    torch.testing.assert_close(seen[:, cfg.W:], gamma_d)
    torch.testing.assert_close(seen[:, :cfg.W], net.feature_layer(net.trunk(x)))


# ---------------------------------------------------------------- hierarchical sampling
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


# ---------------------------------------------------------------- the training step
@pytest.fixture
def run(tmp_path):
    write_scene(tmp_path / "scene")
    return ns.Run(tiny_config(tmp_path / "scene", tmp_path / "out", warmup_iters=10, lr_decay=1))


def test_the_loss_is_the_coarse_plus_the_fine_error_and_both_networks_learn(run):
    """The step's loss equals |C_c - C|^2 + |C_f - C|^2 recomputed from the same rays, and
    the coarse network's gradient is that of its own term alone."""
    state = torch.get_rng_state()
    rays_o, rays_d, target = ns.sample_batch(run.train_views, run.cfg.batch_rays, run.device)
    out = ns.render_batch(run.model, rays_o, rays_d, run.cfg, train=True)
    loss_c, loss_f = F.mse_loss(out["rgb_c"], target), F.mse_loss(out["rgb"], target)
    grads = torch.autograd.grad(loss_c, list(run.model["coarse"].parameters()))
    torch.set_rng_state(state)
    loss, fine_loss, _ = ns.train_step(run, 0)
    assert loss.item() == pytest.approx((loss_c + loss_f).item(), rel=1e-6)
    assert fine_loss.item() == pytest.approx(loss_f.item(), rel=1e-6)
    for g, p in zip(grads, run.model["coarse"].parameters()):
        torch.testing.assert_close(p.grad, g)
    assert any(p.grad.abs().sum() > 0 for p in run.model["fine"].parameters())


def test_the_optimiser_steps_with_the_scheduled_learning_rate(run):
    """Warm-up over 10 iterations, then 10x less every 1000 (lr_decay 1): the rate Adam
    uses at each step is get_lr's, and get_lr's values are the schedule's."""
    for i in (0, 4, 9, 10, 500, 1000, 2000):
        ns.train_step(run, i)
        expected = 5e-4 * min(1.0, (i + 1) / 10) * 0.1 ** (i / 1000)
        assert run.opt.param_groups[0]["lr"] == pytest.approx(expected, rel=1e-12)
    assert ns.get_lr(1000, run.cfg) == pytest.approx(5e-5) and ns.get_lr(2000, run.cfg) == pytest.approx(5e-6)


def test_ema_warm_up_follows_its_formula_and_reaches_the_decay():
    model = torch.nn.Linear(1, 1, bias=False)
    ema = ns.EMA(model, 0.9)
    expected = ema.shadow.weight.item()
    for n in range(1, 120):
        with torch.no_grad():
            model.weight.fill_(float(n))
        ema.update(model)
        d = min(0.9, (1 + n) / (10 + n))            # 0.9 from n = 80 on
        expected = d * expected + (1 - d) * n
        assert ema.shadow.weight.item() == pytest.approx(expected, rel=1e-5), n


# ---------------------------------------------------------------- SSIM
def ssim_float64(x, y, sigma=1.5, size=11):
    """SSIM written from Wang et al. (2004) with numpy loops: Gaussian-weighted means,
    variances and covariance over every valid 11x11 window, per channel, then the mean."""
    half = size // 2
    g = np.exp(-(np.arange(size) - half) ** 2 / (2 * sigma ** 2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    vals = []
    for c in range(x.shape[2]):
        for i in range(x.shape[0] - size + 1):
            for j in range(x.shape[1] - size + 1):
                a, b = x[i:i + size, j:j + size, c], y[i:i + size, j:j + size, c]
                ma, mb = (w * a).sum(), (w * b).sum()
                va, vb = (w * (a - ma) ** 2).sum(), (w * (b - mb) ** 2).sum()
                cov = (w * (a - ma) * (b - mb)).sum()
                vals.append((2 * ma * mb + c1) * (2 * cov + c2) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2)))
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
    assert 0.3 < want < 0.95


def test_the_coarse_network_takes_its_own_width_and_the_fine_one_the_paper_s():
    widths = lambda m: {name: net.pts_layers[0].out_features for name, net in m.items()}   # noqa: E731
    assert widths(ns.make_model(ns.Config(W=32, D=3, skip=0))) == {"coarse": 32, "fine": 32}   # 0: the paper's W
    model = ns.make_model(ns.Config(W=32, W_coarse=8, D=3, skip=0))
    assert widths(model) == {"coarse": 8, "fine": 32} and model["coarse"].dir_layer.out_features == 4
    with pytest.raises(ns.UserError, match="W_coarse"):
        ns.check_config(ns.Config(W_coarse=1))
