"""The NeRF MLP's wiring, each property checked where a plausible mistake would break it: the skip
connection, the view-independent density, the W/2 view branch, the coarse network's own width, and an
initialisation from which sigma can learn."""

import pytest
import torch
import torch.nn.functional as F

import nerf_single as ns


def small_net(**kw):
    torch.manual_seed(0)
    cfg = ns.Config(**{**dict(W=32, D=4, skip=1, L_pos=3, L_dir=2), **kw})
    return ns.NeRF(cfg.L_pos, cfg.L_dir, cfg.D, cfg.W, cfg.skip), cfg


def inputs_of(layer, run):
    """The input tensor `layer` receives while run() executes."""
    seen = []
    hook = layer.register_forward_pre_hook(lambda m, a: seen.append(a[0].detach()))
    run()
    hook.remove()
    return seen[0]


@pytest.mark.parametrize("skip", [0, 1, 2])
def test_the_layer_after_skip_sees_its_input_and_gamma_x(skip):
    net, cfg = small_net(skip=skip)
    x, d = torch.randn(5, 3), F.normalize(torch.randn(5, 3), dim=-1)
    gamma = ns.positional_encoding(x, cfg.L_pos)
    after_skip = inputs_of(net.pts_layers[skip + 1], lambda: net(x, d))
    assert after_skip.shape == (5, cfg.W + gamma.shape[-1])
    torch.testing.assert_close(after_skip[:, cfg.W :], gamma)
    # and the first W columns are layer `skip`'s activations, recomputed by hand
    h = gamma
    for layer in net.pts_layers[: skip + 1]:
        h = F.relu(layer(h))
    torch.testing.assert_close(after_skip[:, : cfg.W], h)
    # every other layer sees W inputs only
    for i, layer in enumerate(net.pts_layers[1:], 1):
        assert layer.in_features == cfg.W + (gamma.shape[-1] if i == skip + 1 else 0)


def test_density_does_not_depend_on_the_view_and_colour_does():
    net, cfg = small_net()
    with torch.no_grad():  # large weights: a colour far from its mean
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
    torch.testing.assert_close(seen[:, cfg.W :], gamma_d)
    torch.testing.assert_close(seen[:, : cfg.W], net.feature_layer(net.trunk(x)))


def test_the_coarse_network_takes_its_own_width_and_the_fine_one_the_paper_s():
    widths = lambda m: {name: net.pts_layers[0].out_features for name, net in m.items()}  # noqa: E731
    assert widths(ns.make_model(ns.Config(W=32, D=3, skip=0))) == {"coarse": 32, "fine": 32}  # 0: the paper's W
    model = ns.make_model(ns.Config(W=32, W_coarse=8, D=3, skip=0))
    assert widths(model) == {"coarse": 8, "fine": 32} and model["coarse"].dir_layer.out_features == 4


def test_far_fewer_new_networks_are_born_with_no_positive_density_than_with_pytorch_s_initialisation():
    """sigma passes a ReLU: a network born with sigma <= 0 at every point of the scene gets no gradient through it
    and never learns it. Of the CPU preset's 40 networks of seeds 0-19, PyTorch's own initialisation (each layer's
    reset_parameters) leaves 12 so, the original code's (Glorot-uniform weights, zero biases) one (at 2,000, 5,000 or
    20,000 random points of lego's box alike)."""
    pts = (torch.rand(5000, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1) * 1.5
    cfg = ns.Config(**{k: v for k, v in ns.PRESETS["cpu"].items() if k in ("W", "W_coarse")})
    dead = {"ours": 0, "pytorch": 0}
    for seed in range(20):
        torch.manual_seed(seed)
        model = ns.make_model(cfg)
        assert all(m.bias.abs().max() == 0 for m in model.modules() if isinstance(m, torch.nn.Linear))
        for init in dead:
            if init == "pytorch":
                torch.manual_seed(seed)
                for m in model.modules():
                    if isinstance(m, torch.nn.Linear):
                        m.reset_parameters()
            with torch.no_grad():
                dead[init] += sum(not (net.density(pts) > 0).any() for net in model.values())
    assert dead["ours"] <= 1 and dead["pytorch"] >= 10, dead
