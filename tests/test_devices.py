"""The program on the devices its users have and this machine has not: on a CUDA GPU and on a Mac's MPS
(faked on the CPU by tests/fake_device.py), every tensor a run holds is on the run's device, no op mixes
devices, and nothing makes float64 on MPS; the precision each device trains in."""

import dataclasses
import math
import os

import pytest
import torch

import mesh
import nerf_single as ns
from conftest import tiny_config
from data.builtin import prepare as builtin
from fake_device import DeviceMismatch, FakeDevice, OnDevice, on_device, tensors_of

DEVICES = ("cuda", "mps")
# a scene of each space the program trains in, and one seen through lenses (per-view intrinsics and distortion)
SPACES = {"box": "blender", "ndc": "forward", "contract": "around", "lens": "colmap"}


@pytest.fixture(scope="module")
def scene_dirs(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("scenes"))
    return {
        "box": builtin.write_scene(os.path.join(root, "box"), 8, splits={"train": 4, "val": 1, "test": 2}),
        "ndc": builtin.write_forward_scene(os.path.join(root, "ndc"), 16, n_views=9),
        "contract": builtin.write_around_scene(os.path.join(root, "contract"), 16, n_views=9),
        "lens": builtin.write_colmap_scene(os.path.join(root, "lens"), 16, n_views=9),
    }


def device_config(scene_dir, out_dir, device, sampler, **kw):
    """A tiny run on `device` whose grid (occupancy) is measured from its first step on, in fp32: the fake device
    computes on the CPU (tests/fake_device.py)."""
    base = dict(device=device, sampler=sampler, res=8, occ_res=16, occ_warmup=1, occ_every=1, testskip=0)
    return tiny_config(scene_dir, out_dir, **{**base, **kw})


def off_device(obj, device, where="run"):
    """Where obj holds a tensor that is not on the fake `device`, but for CPU scalars, which go with any device
    (Adam's step counts are)."""
    return [w for w, t in tensors_of(obj, where) if not on_device(t, device) and t.dim() > 0]


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.parametrize("sampler", ("uniform", "occupancy"))
@pytest.mark.parametrize("device", DEVICES)
def test_a_run_holds_every_tensor_on_its_device_before_and_after_its_steps(
    scene_dirs, tmp_path, device, sampler, space
):
    """Set up and 3 steps (the grid measured after each, a full sweep first): networks, EMA, optimiser, scaler,
    grid, the training images and their cameras all on the device, every op on one device. The held-out views stay
    on the CPU (rendered a view at a time): only their poses move, view by view."""
    cfg = device_config(scene_dirs[space], tmp_path, device, sampler)
    with FakeDevice(device):
        run = ns.Run(cfg)
        held = run.holdout_views
        run.holdout_views = None
        assert run.device.type == device and off_device(run, device) == []
        assert not any(isinstance(t, OnDevice) for _, t in tensors_of(held))
        for i in range(3):
            ns.timed_step(run, i)
        assert off_device(run, device) == []
        assert run.it == 3 and len(run.opt.state) == len(list(run.model.parameters()))
        if sampler == "occupancy":
            assert 0 < run.grid.occupied.float().mean().item() < 1  # measured, on the device
        assert (run.train_views.camera.dist is not None) == (space == "lens")


def program(cfg):
    """Train (2 iterations, then resumed to 4), eval, render and mesh.py: the checkpoint's iteration and weights
    (the networks' and the EMA's), eval's results, the video and the mesh's bytes."""
    ns.train(dataclasses.replace(cfg, n_iters=2))
    ckpt = os.path.join(cfg.out_dir, "run", "latest.pt")
    ns.train(ns.load_checkpoint(ckpt, {"n_iters": 4})[1], resume=ckpt)
    result, video = ns.run_eval(ckpt), ns.run_render(ckpt, n_frames=2)
    picture = os.path.join(cfg.out_dir, "mesh.png")
    assert mesh.main(["--checkpoint", ckpt, "--res", "8", "--threshold", "1e-3", "--picture", picture]) == 0
    state = torch.load(ckpt, weights_only=True)
    weights = {**state["model"], **{f"ema.{k}": v for k, v in state["ema"]["shadow"].items()}}
    with open(os.path.join(cfg.out_dir, "run", "mesh_4.ply"), "rb") as f:
        return state["iter"], weights, result, video, f.read()


@pytest.mark.parametrize("sampler", ("uniform", "occupancy"))
@pytest.mark.parametrize("device", DEVICES)
def test_train_resume_eval_render_and_mesh_on_the_device(scene_dirs, tmp_path, monkeypatch, device, sampler):
    """The whole program on the device: training with checkpoints, a val evaluation and a video, a resumed run,
    eval, render and mesh.py; to the bit the CPU's weights, scores and mesh (the fake device computes on it)."""
    monkeypatch.setattr(ns, "VIDEO_FRAMES", 2)  # the training videos' frames: 2, not 24, of 8 x 8 pixels
    cfg = device_config(scene_dirs["box"], tmp_path / "dev", device, sampler, n_iters=4, i_save=2, i_test=4, i_video=4)
    with FakeDevice(device):
        ours = program(cfg)
    theirs = program(dataclasses.replace(cfg, device="cpu", out_dir=str(tmp_path / "cpu")))
    assert ours[0] == theirs[0] == 4 and ours[2]["device"] == device and theirs[2]["device"] == "cpu"
    assert ours[1].keys() == theirs[1].keys() and all(torch.equal(ours[1][k], v) for k, v in theirs[1].items())
    assert (ours[2]["psnr"], ours[2]["ssim"]) == (theirs[2]["psnr"], theirs[2]["ssim"])
    assert os.path.getsize(ours[3]) > 0 and ours[4] == theirs[4]


@pytest.mark.parametrize("device", DEVICES)
def test_the_metrics_take_images_on_the_device(device):
    """psnr and ssim of images on the device, as on the CPU (ssim in float64 on the CPU: MPS has none)."""
    torch.manual_seed(0)
    img, gt = torch.rand(2, 12, 10, 3).unbind()
    with FakeDevice(device):
        on = [x.to(device) for x in (img, gt)]
        assert ns.ssim(*on) == ns.ssim(img, gt) and ns.psnr(*on) == ns.psnr(img, gt)


@pytest.mark.parametrize("device", DEVICES)
def test_the_fake_device_fails_where_the_device_would_and_nowhere_else(device):
    """What CUDA and MPS raise (a CPU tensor in a device op, a CPU tensor indexed by device indices, numpy of a
    device tensor; on MPS float64); what they allow (CPU scalars and indices, copies, .cpu(), autograd through a
    move); the numbers; the patches undone after."""
    x, available = torch.arange(6.0), (torch.cuda.is_available(), torch.backends.mps.is_available())
    with FakeDevice(device):
        d = x.to(device)
        for bad in (lambda: d + x, lambda: x[torch.arange(2).to(device)], lambda: torch.stack([d, x])):
            with pytest.raises(DeviceMismatch):
                bad()
        with pytest.raises(TypeError, match="numpy"):
            d.numpy()
        assert torch.equal((d[torch.tensor([1, 3])] * torch.tensor(2.0)).cpu(), torch.tensor([2.0, 6.0]))
        d[torch.arange(2)] = torch.zeros(2).to(device)
        y = torch.zeros(6, device=device).copy_(x)
        assert y.device.type == device and torch.equal(y.cpu(), x) and d.tolist() == [0, 0, 2, 3, 4, 5]
        w = torch.ones(3, requires_grad=True)
        (w.to(device) * torch.arange(3.0).to(device)).sum().backward()
        assert torch.equal(w.grad, torch.arange(3.0))
        if device == "mps":
            with pytest.raises(DeviceMismatch, match="float64"):
                d.double()
        else:
            assert d.double().dtype == torch.float64
    assert (torch.cuda.is_available(), torch.backends.mps.is_available()) == available


def test_auto_picks_fp16_on_cuda_bf16_on_mps_and_on_a_cpu_what_it_computes_fast(
    monkeypatch, capsys, tmp_path, scene_dirs
):
    """device auto: cuda, then mps, then cpu. precision auto: fp16 on CUDA (with the GradScaler), bf16 on MPS; on a
    CPU bf16 where the probe measured it faster (native bf16) by BF16_GAIN, else fp32, and the run's first line
    says which and why. A forced precision is kept wherever it runs."""
    for device, dtype in (("cuda", torch.float16), ("mps", torch.bfloat16)):
        with FakeDevice(device):
            picked = ns.pick_device("auto")
            assert picked.type == device and ns.pick_precision("auto", picked)[0] == dtype
            assert ns.pick_precision("fp32", picked) == (None, "as asked")
    cpu = torch.device("cpu")
    cases = [(False, 4.0, torch.bfloat16, "4.0x faster"), (False, 0.15, None, "6.7x slower"),
             (False, 1.1, None, "1.1x faster"), (True, 0.9, torch.bfloat16, "1.1x slower")]  # fmt: skip
    for native, gain, dtype, says in cases:
        monkeypatch.setattr(ns, "native_bf16", lambda native=native: native)
        monkeypatch.setattr(ns, "bf16_speedup", lambda width, gain=gain: gain)
        has = ", which has native bf16" if native else ""
        assert ns.pick_precision("auto", cpu) == (dtype, f"auto: bf16 measured {says} than fp32 on this CPU{has}")
    assert ns.pick_precision("bf16", cpu)[0] == torch.bfloat16
    monkeypatch.setattr(ns, "native_bf16", lambda: False)
    monkeypatch.setattr(ns, "bf16_speedup", lambda width: 0.15)
    ns.train(device_config(scene_dirs["box"], tmp_path, "cpu", "uniform", precision="auto", n_iters=1, i_save=1))
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("mini-NeRF | cpu fp32 (auto: bf16 measured 6.7x slower than fp32 on this CPU) |"), first


def test_the_bf16_probe_times_both_precisions_of_one_layer():
    """bf16_speedup is fp32's time over bf16's, each the best of its tries after a warm-up, the two taken in
    turns on one thread; the run's threads are given back."""
    ticks = iter([0.0, 9.0, 10.0, 30.0,  # warm-ups: fp32 9 s, bf16 20 s
                  40.0, 42.0, 50.0, 55.0,  # fp32 2 s, bf16 5 s
                  60.0, 61.0, 70.0, 74.0,  # fp32 1 s, bf16 4 s
                  80.0, 83.0, 90.0, 96.0])  # fmt: skip  # fp32 3 s, bf16 6 s
    threads, seen = torch.get_num_threads(), []
    clock = lambda: seen.append(torch.get_num_threads()) or next(ticks)
    assert ns.bf16_speedup(8, points=4, clock=clock) == 1 / 4
    assert set(seen) == {1} and torch.get_num_threads() == threads
    assert 0 < ns.bf16_speedup(8, points=4) < math.inf  # a real measurement of this CPU
