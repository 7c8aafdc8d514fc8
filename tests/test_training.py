"""The training step: the batch of rays (pre-crop, half-precision images), the two-term loss, the
learning rate Adam uses, the LR schedule, the EMA, and the guards against non-finite numbers and a
scene collapsed to empty space."""

import dataclasses
import json
import math
import os
import re
import types

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nerf_single as ns
import runtime
from conftest import cli_flags, cpu_fp16_autocast, tiny_config, write_scene
from data.blender import pose_spherical
from data.scenes import Camera, Views


def test_sample_batch_reads_half_precision_images_as_float32():
    """Each pixel's colour names its (image, row, column), exactly in float16, beside a
    random float16 value that the target must carry unchanged, as its alpha must its own."""
    N, H, W = 3, 8, 16
    torch.manual_seed(0)
    k, j, i = torch.meshgrid(torch.arange(N), torch.arange(H), torch.arange(W), indexing="ij")
    images = torch.stack([k / 4 + j / 32, i / W, torch.rand(N, H, W)], -1).half()
    poses = torch.stack([pose_spherical(120.0 * n, -30.0, 4.0) for n in range(N)])
    camera = Camera(H, W, torch.tensor([[9.0, 11.0]]).expand(N, 2), torch.tensor([[7.0, 4.5]]).expand(N, 2))
    alphas = torch.rand(N, H, W).half()
    views = Views(images, alphas, poses, camera)
    rays_o, rays_d, target, alpha = ns.sample_batch(views, 2000, torch.device("cpu"))
    assert target.dtype == alpha.dtype == torch.float32 and rays_o.dtype == rays_d.dtype == torch.float32
    kk, jj = (target[:, 0] * 4).floor().long(), ((target[:, 0] * 32) % 8).round().long()
    ii = (target[:, 1] * W).round().long()
    assert len(set(zip(kk.tolist(), jj.tolist(), ii.tolist()))) > 350
    assert torch.equal(target, images[kk, jj, ii].float()) and torch.equal(alpha, alphas[kk, jj, ii].float())
    for n in range(N):
        o, d = ns.get_rays(H, W, (9.0, 11.0), poses[n], (7.0, 4.5))
        m = kk == n
        assert m.sum() > 100
        torch.testing.assert_close(rays_d[m], d[jj[m], ii[m]])
        torch.testing.assert_close(rays_o[m], o[jj[m], ii[m]])


def test_precrop_samples_only_the_centre():
    N, H, W = 3, 6, 10
    j, i = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    images = torch.stack([torch.stack([j / H, i / W, torch.full((H, W), k / N)], -1) for k in range(N)]).float()
    poses = torch.stack([pose_spherical(120.0 * k, -30.0, 4.0) for k in range(N)])
    camera = Camera(H, W, torch.full((N, 2), 7.0), torch.tensor([[W / 2, H / 2]]).expand(N, 2))
    views = Views(images, torch.ones(N, H, W), poses, camera)
    torch.manual_seed(0)
    for frac, rows, cols in [(0.5, range(2, 4), range(3, 7)), (None, range(H), range(W))]:
        rays_o, rays_d, target, _ = ns.sample_batch(views, 3000, torch.device("cpu"), frac)
        jj, ii, kk = ((target[:, c] * n).round().long() for c, n in enumerate((H, W, N)))
        assert set(zip(jj.tolist(), ii.tolist())) == {(a, b) for a in rows for b in cols}
        for k in range(N):  # and each ray is its pixel's ray
            o, d = ns.get_rays(H, W, 7.0, poses[k])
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


@pytest.fixture
def run(tmp_path):
    write_scene(tmp_path / "scene")
    return ns.Run(tiny_config(tmp_path / "scene", tmp_path / "out", warmup_iters=10, lr_decay=1))


def test_the_loss_is_the_coarse_plus_the_fine_error_and_both_networks_learn(run):
    """The step's loss equals |C_c - C|^2 + |C_f - C|^2 recomputed from the same rays, and
    the coarse network's gradient is that of its own term alone."""
    state = torch.get_rng_state()
    rays_o, rays_d, target, _ = ns.sample_batch(run.train_views, run.cfg.batch_rays, run.device)
    out = ns.render_batch(run.model, rays_o, rays_d, ns.unit(rays_d), ns.sampling(run.cfg), training=True)
    loss_c, loss_f = F.mse_loss(out["rgb_c"], target), F.mse_loss(out["rgb"], target)
    grads = torch.autograd.grad(loss_c, list(run.model["coarse"].parameters()))
    torch.set_rng_state(state)
    loss, fine_loss, _ = ns.train_step(run, 0)
    assert loss.item() == pytest.approx((loss_c + loss_f).item(), rel=1e-6)
    assert fine_loss.item() == pytest.approx(loss_f.item(), rel=1e-6)
    for g, p in zip(grads, run.model["coarse"].parameters()):
        torch.testing.assert_close(p.grad, g)
    assert any(p.grad.abs().sum() > 0 for p in run.model["fine"].parameters())


@pytest.mark.parametrize("random_bkgd", [False, True])
def test_on_a_random_background_white_fog_over_a_transparent_pixel_costs_what_it_hides(run, monkeypatch, random_bkgd):
    """Truth composited on white (alpha 0: white; alpha 1: 0.3) against renders of white fog (acc 0.5 fine, 0.25
    coarse: white on white) and of an opaque surface (0.5 fine, 0.1 coarse). On white the fog costs nothing; on one
    random colour b a ray each term is |C + (1 - acc)(b - 1) - (C* + (1 - alpha)(b - 1))|^2, so the fog costs
    (acc - alpha)^2 (b - 1)^2, and the opaque pixels what they cost on white. The fine error the step returns for
    the log is the one on white, as the held-out views are scored."""
    n = half = run.cfg.batch_rays // 2
    fog = torch.arange(2 * n) < half  # the first half; the second is opaque
    target, alpha = torch.where(fog[:, None], 1.0, 0.3).expand(2 * n, 3), fog.logical_not().float()
    batch = ns.sample_batch(run.train_views, 2 * n, run.device)[:2] + (target, alpha)
    monkeypatch.setattr(ns, "sample_batch", lambda *a, **k: batch)
    zero = sum(p.sum() for p in run.model.parameters()) * 0  # the renders depend on the weights: a backward runs
    acc, acc_c = torch.where(fog, 0.5, 1.0), torch.where(fog, 0.25, 1.0)
    out = {"rgb": torch.where(fog[:, None], 1.0, 0.5).expand(2 * n, 3) + zero, "acc": acc, "acc_c": acc_c}
    out["rgb_c"] = torch.where(fog[:, None], 1.0, 0.1).expand(2 * n, 3) + zero
    monkeypatch.setattr(ns, "render_batch", lambda *a, **k: out)
    assert run.random_bkgd is False  # tiny_config's: the paper's background
    run.random_bkgd = random_bkgd
    torch.manual_seed(7)
    b = torch.rand(2 * n, 3)  # the step's one draw
    torch.manual_seed(7)
    loss, loss_f, _ = ns.train_step(run, 0)
    hidden = (b[fog] - 1) ** 2 if random_bkgd else torch.zeros(half, 3)
    expected_f = torch.cat([(0.5 - 0.0) ** 2 * hidden, torch.full((n, 3), 0.2**2)]).mean()
    expected_c = torch.cat([(0.25 - 0.0) ** 2 * hidden, torch.full((n, 3), 0.2**2)]).mean()
    assert loss.item() == pytest.approx((expected_c + expected_f).item(), rel=1e-5)
    assert (loss.item() > 0.04 + 1e-3) == random_bkgd  # the fog's cost, above the opaque pixels' 2 x 0.04 / 2
    assert loss_f.item() == pytest.approx(0.02, rel=1e-5)  # the log's: the fine error on white, where fog is white


@pytest.mark.parametrize("opaque", [False, True])
def test_random_backgrounds_are_drawn_only_where_the_images_have_transparency(tmp_path, opaque):
    """A photograph's pixels are all opaque (alpha 1): a random colour would only punish a render for what it does
    not cover, so a scene without transparency trains on its own background."""
    write_scene(tmp_path / "scene")
    if opaque:
        for png in (tmp_path / "scene").glob("*/*.png"):
            img = imageio.imread(png)
            img[..., 3] = 255
            imageio.imwrite(png, img)
    run = ns.Run(tiny_config(tmp_path / "scene", tmp_path / "out", random_bkgd=True))
    assert run.random_bkgd is not opaque


def test_the_optimiser_steps_with_the_scheduled_learning_rate(run):
    """Warm-up over 10 iterations, then 10x less every 1000 (lr_decay 1): the rate Adam
    uses at each step is the schedule's."""
    for i in (0, 4, 9, 10, 500, 1000, 2000):
        ns.train_step(run, i)
        expected = 5e-4 * min(1.0, (i + 1) / 10) * 0.1 ** (i / 1000)
        assert run.opt.param_groups[0]["lr"] == pytest.approx(expected, rel=1e-12)


def test_lr_schedule_warmup_then_exponential_decay():
    cfg = ns.Config(lr=5e-4, warmup_iters=1000, lr_decay=250)
    assert ns.get_lr(0, cfg.lr, cfg.warmup_iters, cfg.lr_decay) == pytest.approx(5e-4 / 1000 * 0.1 ** (0 / 250_000))
    assert ns.get_lr(499, cfg.lr, cfg.warmup_iters, cfg.lr_decay) == pytest.approx(5e-4 * 0.5 * 0.1 ** (499 / 250_000))
    assert ns.get_lr(250_000, cfg.lr, cfg.warmup_iters, cfg.lr_decay) == pytest.approx(5e-5)
    assert ns.get_lr(500_000, cfg.lr, cfg.warmup_iters, cfg.lr_decay) == pytest.approx(5e-6)
    lrs = [ns.get_lr(i, cfg.lr, cfg.warmup_iters, cfg.lr_decay) for i in range(0, 3000, 10)]
    peak = int(np.argmax(lrs))
    assert 98 <= peak <= 100  # rises to step ~1000, then falls
    assert all(a < b for a, b in zip(lrs[:peak], lrs[1 : peak + 1]))
    assert all(a > b for a, b in zip(lrs[peak:], lrs[peak + 1 :]))


def test_ema_warm_up_follows_its_formula_and_reaches_the_decay():
    model = torch.nn.Linear(1, 1, bias=False)
    ema = ns.EMA(model, 0.9)
    assert not ema.shadow.weight.requires_grad  # a copy the optimiser never sees
    expected = ema.shadow.weight.item()
    for n in range(1, 120):
        with torch.no_grad():
            model.weight.fill_(float(n))
        ema.update(model)
        d = min(0.9, (1 + n) / (10 + n))  # 0.9 from n = 80 on
        expected = d * expected + (1 - d) * n
        assert ema.shadow.weight.item() == pytest.approx(expected, rel=1e-5), n


def all_finite(state):
    if isinstance(state, dict):
        return all(all_finite(v) for v in state.values())
    return not torch.is_tensor(state) or not state.is_floating_point() or bool(torch.isfinite(state).all())


def poison_batches(monkeypatch, at):
    """Targets of the `at`-th training batch (1-based) are NaN: the loss of that step is."""
    calls = []
    sample = ns.sample_batch

    def poisoned(*a, **k):
        rays_o, rays_d, target, alpha = sample(*a, **k)
        calls.append(1)
        return rays_o, rays_d, target * float("nan") if len(calls) == at else target, alpha

    monkeypatch.setattr(ns, "sample_batch", poisoned)


def test_non_finite_loss_stops_at_its_iteration(tmp_path, monkeypatch):
    write_scene(tmp_path / "scene")
    poison_batches(monkeypatch, 4)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=10, i_save=2)
    with pytest.raises(runtime.NonFiniteError, match=r"iteration 4: the loss is nan"):
        ns.train(cfg)
    run = tmp_path / "out" / "run"
    assert sorted(f for f in os.listdir(run) if f != "metrics.jsonl") == ["ckpt_000002.pt", "latest.pt"]
    latest = torch.load(run / "latest.pt", weights_only=True)
    assert latest["iter"] == 2 and all_finite(latest)


def test_non_finite_loss_message_on_the_command_line(tmp_path, monkeypatch, capsys):
    write_scene(tmp_path / "scene")
    poison_batches(monkeypatch, 3)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out")
    assert ns.main(["train", *cli_flags(cfg)]) == 1
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error" in line]  # the rest is the progress bar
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
    with pytest.raises(runtime.NonFiniteError, match="iteration 3: non-finite gradients"):
        ns.train(cfg)
    assert torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)["iter"] == 2


@pytest.mark.skipif(not cpu_fp16_autocast(), reason="this PyTorch has no fp16 autocast on the CPU")
def test_fp16_grad_scaler_skips_a_non_finite_gradient(tmp_path, monkeypatch):
    """With fp16 the documented choice is the GradScaler's: skip the step, lower the scale."""
    write_scene(tmp_path / "scene")
    hook_gradients(monkeypatch, 3)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=6, i_save=6, precision="fp16")
    ns.train(cfg)
    state = torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)
    assert state["iter"] == 6 and all_finite(state)
    assert state["scaler"]["scale"] < 2.0**16  # at least the poisoned step was skipped


def test_non_finite_weights_never_reach_a_checkpoint(tmp_path, monkeypatch):
    write_scene(tmp_path / "scene")
    update = ns.EMA.update

    def poisoned_update(self, model):
        update(self, model)
        if self.n == 4:  # after the 4th optimiser step
            with torch.no_grad():
                model["coarse"].sigma_layer.bias.fill_(float("nan"))

    monkeypatch.setattr(ns.EMA, "update", poisoned_update)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=10, i_save=2)
    with pytest.raises(runtime.NonFiniteError, match="iteration 4: non-finite weights, checkpoint not written"):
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

    def collapsed(cfg):  # density 0 everywhere: only background
        model = make(cfg)
        for net in model.values():
            torch.nn.init.constant_(net.sigma_layer.bias, -100.0)
        return model

    monkeypatch.setattr(ns, "make_model", collapsed)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=20, i_print=5, collapse_check=10, lr=1e-9)
    ns.train(cfg)
    out = capsys.readouterr().out
    warnings = [line for line in out.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "at iteration 10," in warnings[0] and "collapsed" in warnings[0], out
    assert f"({-20 * math.log10(1 - 128 / 255):.2f} dB)" in warnings[0]


def test_a_run_that_learns_nothing_says_so_once_with_what_to_try(tmp_path, capsys):
    """At stall_check a train PSNR less than STALL_DB over the first FIRST_ITERS iterations' is a warning that
    names the settings to change (lr 1e-9: the network never moves); a run that learns, or one resumed (its
    first iterations not seen), has none."""
    grey_scene(tmp_path / "scene")
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=40, i_print=10, stall_check=30, lr=1e-9)
    ns.train(cfg)
    out = capsys.readouterr().out
    psnrs = [float(line.split("batch psnr ")[1].split(" dB")[0]) for line in out.splitlines() if "train-batch" in line]
    warnings = [line for line in out.splitlines() if line.startswith("warning:")]
    said = re.fullmatch(
        r"warning: train PSNR (\S+) dB at iteration 30, (\S+) dB on the first 20 iterations' \((\S+) dB\): it is "
        r"learning nothing; .*",
        warnings[0],
    )
    now, gain, first = map(float, said.groups())  # the first 20: the mean of the log lines at 10 and 20
    assert len(warnings) == 1 and now == psnrs[2] and first == pytest.approx((psnrs[0] + psnrs[1]) / 2, abs=0.01)
    assert gain == pytest.approx(now - first, abs=0.01) and gain < ns.STALL_DB
    assert "learning nothing; try another --lr (now 1e-09), a new --seed, or another --scene_space (now box)" in out
    learns = dataclasses.replace(cfg, lr=5e-3, run_name="learns")
    ns.train(learns)
    out = capsys.readouterr().out
    psnrs = [float(line.split("batch psnr ")[1].split(" dB")[0]) for line in out.splitlines() if "train-batch" in line]
    assert psnrs[2] > psnrs[0] + ns.STALL_DB and "warning:" not in out, out
    ns.train(dataclasses.replace(cfg, n_iters=10, run_name="resumed"))
    path = os.path.join(cfg.out_dir, "resumed", "ckpt_000010.pt")
    ns.train(ns.load_checkpoint(path, {"n_iters": 40})[1], path)
    out = capsys.readouterr().out
    assert "iter 000030" in out and "warning:" not in out, out


def test_no_collapse_warning_when_training_beats_the_background(tmp_path, capsys):
    grey_scene(tmp_path / "scene")
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=20, i_print=5, collapse_check=10, lr=5e-3)
    ns.train(cfg)
    out = capsys.readouterr().out
    assert "iter 000010" in out and "warning:" not in out, out


def test_the_end_of_a_run_under_a_time_budget_takes_its_share_of_it_at_most(tmp_path, monkeypatch, capsys):
    """At a time budget's end the held-out views are scored while end_share of the budget lasts, the next view
    predicted by the mean of those done, and the video is left to render if its frames would not fit: the score is
    the mean of the views scored. end_share 0 scores every view and films. A clock that only a render moves."""
    write_scene(tmp_path / "scene", n=12)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", time_budget=7.0, end_share=0.1, testskip=1)
    render, now = ns.render_image, [0.0]

    def slow_render(*args, **kw):  # 0.2 s a view: 3 fit into 0.7 s (a 4th would end at 0.8 s)
        now[0] += 0.2
        return render(*args, **kw)

    clock = types.SimpleNamespace(perf_counter=lambda: now[0], monotonic=lambda: now[0])
    for module in (ns, runtime):
        monkeypatch.setattr(module, "time", clock)
    monkeypatch.setattr(ns, "render_image", slow_render)
    run_dir = ns.train(cfg)
    out = capsys.readouterr().out
    record = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))][-1]
    assert record["val_views"] == 3 and now[0] == pytest.approx(0.6), (record, out)
    assert "3 of 12 val views, all end_share 0.1 allowed" in out
    assert "no video (its 24 frames would take ~5 s, past end_share's time)" in out  # 24 x 0.2 s > 0.1 s left
    assert not [f for f in os.listdir(run_dir) if f.endswith(".mp4")]
    r = ns.restore(os.path.join(run_dir, "latest.pt"))
    views = ns.scenes.load_views(r.cfg, "val", skip=1)
    first3 = views._replace(images=views.images[:3], alphas=views.alphas[:3], poses=views.poses[:3])
    assert record["val_psnr"] == pytest.approx(ns.evaluate(r.model, first3, r.cfg, r.dtype)["psnr"], abs=1e-6)

    before = now[0]
    run_dir = ns.train(dataclasses.replace(cfg, end_share=0.0, run_name="whole"))
    record = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))][-1]
    assert record["val_views"] == 12 and now[0] - before == pytest.approx(0.2 * (12 + 24))
    assert os.path.exists(os.path.join(run_dir, "video_000010.mp4"))
