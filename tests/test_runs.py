"""Runs and checkpoints: exact resume, eval and render from a checkpoint, and no run lost or silently
wrong (signals, kill -9, a full disk, a failing evaluation, out of memory), the whole program on the
built-in scene. Signals and kills run the program in subprocesses on tiny scenes."""

import errno
import functools
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import types

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import nerf_single as ns
import runtime
from conftest import (
    ROOT,
    cli_flags,
    load_blender,
    occ_config,
    snapshot,
    tiny_config,
    write_scene,
)
from data import scenes
from data.blender import pose_spherical
from data.builtin import prepare as builtin


def start(args, cwd):
    return subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "nerf_single.py"), "train", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_iterations(proc, n, timeout=60):
    """Read the log until n iteration lines have come; returns them."""
    lines, deadline = [], time.time() + timeout
    while len(lines) < n and time.time() < deadline:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        lines += [line] if line.startswith("iter ") else []
    return lines


def logged_iterations(run):
    return [r["iter"] for r in map(json.loads, open(os.path.join(run, "metrics.jsonl"))) if "loss" in r]


@pytest.fixture
def scene(tmp_path):
    write_scene(tmp_path / "scene")
    return tmp_path / "scene"


@pytest.mark.parametrize("sampler", ["uniform", "occupancy"])
def test_a_resumed_run_ends_exactly_where_a_straight_one_does(builtin_root, tmp_path, sampler):
    """10 iterations straight, or 5 and then a resume to 10: the same weights, EMA, grid and log. The
    checkpoint holds the whole run, latest.pt is a copy of the newest numbered one, and the grid
    goes on being updated after the resume."""
    config = functools.partial(occ_config if sampler == "occupancy" else tiny_config, builtin_root)
    ns.train(config(tmp_path / "a", n_iters=10, i_save=10))
    ns.train(config(tmp_path / "b", n_iters=5, i_save=5))
    run = tmp_path / "b" / "run"
    five = torch.load(run / "latest.pt", weights_only=True)
    assert five["iter"] == 5 and five["config"]["n_iters"] == 5
    assert set(five) >= {"model", "ema", "optimizer", "scaler", "rng", "config", "train_time"}
    assert (run / "ckpt_000005.pt").read_bytes() == (run / "latest.pt").read_bytes()
    assert not any(".tmp" in p for p in os.listdir(run))
    ns.train(config(tmp_path / "b", n_iters=10, i_save=10), resume=str(run / "latest.pt"))
    a = torch.load(tmp_path / "a" / "run" / "latest.pt", weights_only=True)
    b = torch.load(run / "latest.pt", weights_only=True)
    assert a["iter"] == b["iter"] == 10
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
        assert torch.equal(a["ema"]["shadow"][k], b["ema"]["shadow"][k]), k
    assert not torch.equal(a["model"]["fine.rgb_layer.weight"], five["model"]["fine.rgb_layer.weight"])  # it trained
    if sampler == "occupancy":
        assert torch.equal(a["grid"]["density"], b["grid"]["density"])
        assert torch.equal(a["grid"]["occupied"], b["grid"]["occupied"])
        assert not torch.equal(five["grid"]["density"], b["grid"]["density"])  # updates after the resume
    assert logged_iterations(run) == [5, 10]


def test_eval_matches_its_pngs_and_render_writes_frames(tmp_path):
    write_scene(tmp_path / "scene", n=4)
    cfg = tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=20)
    ns.train(cfg)
    ckpt = str(tmp_path / "out" / "run" / "latest.pt")
    r = ns.run_eval(ckpt, {})
    out_dir = tmp_path / "out" / "run" / "eval_000020"
    saved = json.load(open(out_dir / "results.json"))
    assert saved["psnr"] == pytest.approx(r["psnr"])
    gt = load_blender(str(tmp_path / "scene"), "test", 8, skip=2).images
    recomputed = []
    for k, view in enumerate(saved["views"]):
        side = imageio.imread(out_dir / f"r_{view['view']:03d}.png").astype(np.float32) / 255
        assert side.shape == (8, 24, 3)
        recomputed.append(ns.psnr(torch.from_numpy(side[:, :8]), gt[k]))
        np.testing.assert_allclose(side[:, 8:16], gt[k].numpy(), atol=0.5 / 255 + 1e-6)
    assert np.mean(recomputed) == pytest.approx(saved["psnr"], abs=0.1)
    assert saved["settings"] == {"sampler": "uniform", "res": 8, "testskip": 2, "chunk": 256, "N_coarse": 8,
                                 "N_fine": 8, "T_min": 1e-4} and saved["overrides"] == {}  # fmt: skip
    # a second evaluation, with other settings, goes to a folder of its own and says what it ran with
    before = snapshot(out_dir)
    ns.run_eval(ckpt, {"chunk": 16})
    again = json.load(open(tmp_path / "out" / "run" / "eval_000020_2" / "results.json"))
    assert again["settings"]["chunk"] == 16 and again["overrides"] == {"chunk": 16} and snapshot(out_dir) == before


def test_render_writes_each_orbit_frame_as_its_camera_sees_it_colour_beside_depth(tmp_path):
    """Every frame of the video is the render of its own orbit camera (within H.264's loss), not a
    copy of another frame: a video of one frame repeated, whose pixels still vary, fails; beside the
    colour, the same render's depth map."""
    write_scene(tmp_path / "scene", n=4)
    ns.train(tiny_config(tmp_path / "scene", tmp_path / "out", n_iters=20, W=32, L_pos=6))
    ckpt = str(tmp_path / "out" / "run" / "latest.pt")
    frames = np.stack(imageio.mimread(ns.run_render(ckpt, {}, n_frames=4, fps=10))).astype(np.float32) / 255
    r = ns.restore(ckpt)
    camera = ns.view_camera(load_blender(str(tmp_path / "scene"), "test", 8).camera, 0)
    renders = [ns.render_image(r.model, camera, pose_spherical(theta, -30.0, 4.0), r.cfg, r.dtype)
               for theta in (0.0, -90.0, -180.0, -270.0)]  # fmt: skip  # the test cameras' orbit, from the first
    space = (r.cfg.scene_space, r.cfg.near, r.cfg.far)
    want = np.stack([torch.cat([rgb, scenes.depth_map(depth, acc, *space)], 1).numpy() for rgb, depth, acc in renders])
    assert frames.shape == want.shape == (4, 8, 16, 3)
    luma = lambda x: x @ np.array([0.299, 0.587, 0.114], np.float32)  # H.264 in yuv420 keeps it at full size
    for k in range(4):
        errors = [np.abs(frames[k, :, :8] - w[:, :8]).mean() for w in want]
        assert int(np.argmin(errors)) == k and errors[k] < 0.05, errors  # another frame's: 0.16 - 0.21
        assert np.abs(luma(frames[k, :, 8:]) - luma(want[k, :, 8:])).mean() < 0.03  # and its depth map beside it


def test_eval_and_render_from_an_occupancy_checkpoint(builtin_root, tmp_path):
    ns.train(occ_config(builtin_root, tmp_path, i_save=8))
    path = str(tmp_path / "run" / "latest.pt")
    r = ns.run_eval(path, {})
    restored, ckpt = ns.restore(path), torch.load(path, weights_only=True)
    cfg, grid = restored.cfg, restored.grid
    assert torch.equal(grid.occupied, ckpt["grid"]["occupied"]) and not grid.occupied.all()
    views = load_blender(builtin_root, "test", 8, skip=cfg.testskip)
    again = ns.evaluate(restored.model, views, cfg, None, grid=grid)
    assert r["psnr"] == pytest.approx(again["psnr"], abs=1e-6) and math.isfinite(r["psnr"])
    assert "depth_mae" in r
    frames = ns.run_render(path, {}, n_frames=2, fps=5)
    assert frames.endswith("render_000008.mp4") and len(imageio.mimread(frames)) == 2
    with pytest.raises(runtime.UserError, match="occupancy grid"):
        ns.run_eval(path, {"occ_res": 4})
    del ckpt["grid"]
    torch.save(ckpt, tmp_path / "nogrid.pt")
    with pytest.raises(runtime.UserError, match="nogrid.pt holds no occupancy grid"):
        ns.run_eval(str(tmp_path / "nogrid.pt"), {})
    # the uniform sampler reads the same weights without a grid: its score is that of its
    # own renders, as the written images show, and not the occupancy sampler's
    uniform = ns.run_eval(str(tmp_path / "nogrid.pt"), {"sampler": "uniform"})
    gt = views.images[0].numpy()
    side = imageio.imread(tmp_path / "eval_000008" / "r_000.png").astype(np.float32) / 255
    assert uniform["views"][0]["psnr"] == pytest.approx(-10 * np.log10(((side[:, :8] - gt) ** 2).mean()), abs=0.1)
    assert abs(uniform["psnr"] - r["psnr"]) > 0.01


def test_the_readme_commands_on_the_built_in_scene(tmp_path, monkeypatch, capsys):
    """train, eval and render on the built-in scene: a tiny network learns held-out views and
    their depth far beyond an untrained one, and the output, as into a pipe or a log file, has
    no progress bar redrawn: the log lines carry the progress."""
    monkeypatch.chdir(tmp_path)
    opts = (
        "--scene_dir builtin --res 32 --W 32 --D 2 --skip 0 --N_coarse 16 --N_fine 16 --batch_rays 256 --lr 2e-3 "
        "--n_iters 400 --warmup_iters 50 --precrop_iters 0 --i_test 10000 --i_video 0 --i_save 10000 "
        "--device cpu --precision fp32 --sampler uniform"
    )
    assert ns.main(["train", *opts.split()]) == 0
    out, err = capsys.readouterr()
    assert "\r" not in err and "it/s" not in err and len(err) < 2000, err[-2000:]
    steps = [line.split(" |")[0] for line in out.splitlines() if line.startswith("iter ") and "| VAL" not in line]
    assert steps == [f"iter {k:06d}" for k in range(100, 401, 100)]
    ckpt = tmp_path / "checkpoints" / "builtin" / "latest.pt"
    assert not [f for f in os.listdir(ckpt.parent) if f.endswith(".mp4")]  # i_video 0: no video, not even at the end
    assert ns.main(["eval", "--checkpoint", str(ckpt)]) == 0
    assert "depth error" in capsys.readouterr().out
    r = json.load(open(tmp_path / "checkpoints" / "builtin" / "eval_000400" / "results.json"))

    run = ns.restore(str(ckpt))
    cfg, model = run.cfg, run.model
    views = load_blender(str(tmp_path / "data" / "builtin" / "32"), "test", 32, skip=cfg.testskip)
    torch.manual_seed(0)
    untrained = ns.evaluate(ns.make_model(cfg), views, cfg, None)
    background = ns.psnr(torch.ones_like(views.images), views.images)
    assert r["psnr"] > untrained["psnr"] + 5 and r["psnr"] > background + 5, (r["psnr"], untrained["psnr"], background)
    assert r["depth_mae"] < 0.5 * untrained["depth_mae"], (r["depth_mae"], untrained["depth_mae"])
    # the depth error is over the pixels the ground truth marks opaque, and only those
    errs = []
    for k in range(len(views.poses)):
        _, depth, _ = ns.render_image(model, ns.view_camera(views.camera, k), views.poses[k], cfg, None)
        m = views.alphas[k] > 0.5
        errs.append((depth[m] - views.depths[k][m]).abs().mean().item())
    assert r["depth_mae"] == pytest.approx(np.mean(errs), rel=1e-4)

    assert ns.main(["render", "--checkpoint", str(ckpt), "--n_frames", "3"]) == 0
    frames = imageio.mimread(tmp_path / "checkpoints" / "builtin" / "render_000400.mp4")
    assert len(frames) == 3 and frames[0].shape == (32, 64, 3)  # colour | depth
    assert np.std(np.stack(frames).astype(np.float32)) > 10


def test_render_uses_the_scenes_intrinsics_and_aspect(tmp_path):
    root = builtin.write_scene(
        str(tmp_path / "s"), 20, height=12, center=(8.0, 7.0), splits={"train": 2, "val": 2, "test": 2}
    )
    cfg = tiny_config(root, tmp_path / "out", res=20, n_iters=2, i_save=2)
    ns.train(cfg)
    video = ns.run_render(str(tmp_path / "out" / "run" / "latest.pt"), {}, n_frames=2, fps=5)
    assert imageio.mimread(video)[0].shape == (12, 40, 3)  # colour | depth


def test_depth_error_is_reported_only_where_there_is_ground_truth(tmp_path):
    write_scene(tmp_path / "plain", n=2)
    root = builtin.write_scene(str(tmp_path / "b"), 8, splits={"test": 2})
    cfg = tiny_config(root, tmp_path / "out", testskip=1)
    torch.manual_seed(0)
    model = ns.make_model(cfg)
    plain = load_blender(str(tmp_path / "plain"), "test", 8)
    assert plain.depths is None and "depth_mae" not in ns.evaluate(model, plain, cfg, None)
    views = load_blender(root, "test", 8)
    r = ns.evaluate(model, views, cfg, None)
    assert r["depth_mae"] == pytest.approx(np.mean([v["depth_mae"] for v in r["views"]]))
    assert r["depth_mae"] > 0


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_saves_the_iteration_reached_and_the_run_resumes_to_the_end(scene, tmp_path, monkeypatch, sig, code):
    cfg = tiny_config(scene, tmp_path / "out", n_iters=100_000, i_print=1, i_save=10**6)
    proc = start(cli_flags(cfg), tmp_path)
    wait_for_iterations(proc, 5)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    run = tmp_path / "out" / "run"
    state = torch.load(run / "latest.pt", weights_only=True)
    reached = state["iter"]
    assert reached >= 5 and (run / f"ckpt_{reached:06d}.pt").exists()
    assert err.strip().splitlines()[-1] == (
        f"stopped: {signal.Signals(sig).name} at iteration {reached}; {run}/latest.pt "
        f"holds iteration {reached}: resume with python nerf_single.py train "
        f"--resume {run}/latest.pt"
    )
    assert not [f for f in os.listdir(run) if ".tmp" in f]
    monkeypatch.chdir(tmp_path)  # the resume in this process: a start costs seconds, and the signal is behind it
    assert ns.main(["train", "--resume", str(run / "latest.pt"), "--n_iters", str(reached + 5)]) == 0
    assert torch.load(run / "latest.pt", weights_only=True)["iter"] == reached + 5
    assert logged_iterations(run) == list(range(1, reached + 6))  # each iteration once


def test_kill_9_at_random_moments_never_loses_the_run(scene, tmp_path):
    """A run that saves every iteration, killed with SIGKILL once during start-up and at three
    random moments of training, and resumed after each: latest.pt always loads, and the run
    ends complete with every iteration logged once."""
    cfg = tiny_config(scene, tmp_path / "out", n_iters=200, i_print=1, i_save=1)
    run, latest = tmp_path / "out" / "run", tmp_path / "out" / "run" / "latest.pt"
    moments, reached = random.Random(0), []
    for kill in range(5):
        proc = start(["--resume", str(latest)] if latest.exists() else cli_flags(cfg), tmp_path)
        if kill == 4:
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 0, err
            break
        if kill:
            wait_for_iterations(proc, 1)
            time.sleep(moments.uniform(0.0, 0.4))
        else:
            time.sleep(1.0)  # still starting: no checkpoint yet
        proc.kill()
        proc.communicate()
        if latest.exists():
            reached.append(torch.load(latest, weights_only=True)["iter"])
    assert len(set(reached)) == 3 and reached == sorted(reached), reached  # each kill landed further on
    assert torch.load(latest, weights_only=True)["iter"] == 200
    assert logged_iterations(run) == list(range(1, 201))
    assert not [f for f in os.listdir(run) if ".tmp" in f]


def test_a_new_run_into_a_folder_that_holds_one_is_refused_and_changes_nothing(scene, tmp_path, capsys):
    cfg = tiny_config(scene, tmp_path / "out", n_iters=4, i_save=2)
    ns.train(cfg)
    before = snapshot(tmp_path / "out")
    assert ns.main(["train", *cli_flags(cfg, n_iters=8)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already holds a run" in err[0] and "--resume" in err[0] and "--run_name" in err[0], err
    assert snapshot(tmp_path / "out") == before


def test_a_moved_run_resumes_in_its_new_folder(scene, tmp_path):
    ns.train(tiny_config(scene, tmp_path / "old", n_iters=4, i_save=2))
    shutil.copytree(tmp_path / "old" / "run", tmp_path / "moved" / "here")
    before = snapshot(tmp_path / "old")
    ns.train(tiny_config(scene, tmp_path / "ignored", n_iters=6), resume=str(tmp_path / "moved" / "here" / "latest.pt"))
    assert snapshot(tmp_path / "old") == before and not (tmp_path / "ignored").exists()
    moved = tmp_path / "moved" / "here"
    state = torch.load(moved / "latest.pt", weights_only=True)
    assert state["iter"] == 6 and (moved / "ckpt_000006.pt").exists()
    assert (state["config"]["out_dir"], state["config"]["run_name"]) == (str(tmp_path / "moved"), "here")
    assert logged_iterations(moved)[-1] == 6


def test_a_full_disk_is_one_line_and_the_previous_checkpoint_loads(scene, tmp_path, monkeypatch, capsys):
    cfg = tiny_config(scene, tmp_path / "out", n_iters=10, i_save=2, i_print=2)
    save, calls = torch.save, []

    def full_disk(obj, path):
        calls.append(1)
        if len(calls) == 2:  # the second checkpoint: half written, then the disk is full
            open(path, "wb").write(b"\0" * 100)
            raise OSError(errno.ENOSPC, "No space left on device")
        save(obj, path)

    monkeypatch.setattr(torch, "save", full_disk)
    assert ns.main(["train", *cli_flags(cfg)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    run = tmp_path / "out" / "run"
    assert len(err) == 1 and err[0].startswith("error: training stopped: iteration 4: cannot write"), err
    assert "No space left on device" in err[0] and f"{run}/latest.pt holds iteration 2" in err[0]
    assert torch.load(run / "latest.pt", weights_only=True)["iter"] == 2
    assert sorted(os.listdir(run)) == ["ckpt_000002.pt", "latest.pt", "metrics.jsonl"]  # no temporary left


def full_disk(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def broken(*args, **kwargs):
    raise RuntimeError("broken on purpose")


@pytest.mark.parametrize(
    "fails, how, what",
    [
        ("evaluate", broken, "the val evaluation failed (RuntimeError: broken on purpose)"),
        ("save_video", broken, "the video failed (RuntimeError: broken on purpose)"),
        ("append_metrics", full_disk, "writing the log failed (OSError: [Errno 28] No space left on device)"),
    ],
)
def test_a_failing_evaluation_video_or_log_is_one_line_after_the_iterations_are_saved(
    scene, tmp_path, monkeypatch, capsys, fails, how, what
):
    """The run's end (iteration 6, its last checkpoint before that at 4): the evaluation, the video or
    the metrics record fails, and iteration 6 is saved first."""
    monkeypatch.setattr(ns, fails, how)
    cfg = tiny_config(scene, tmp_path / "out", n_iters=6, i_save=4, i_print=6)
    assert ns.main(["train", *cli_flags(cfg)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: training stopped: iteration 6: {what}"), err
    assert torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)["iter"] == 6


def test_output_closed_by_its_reader_stops_the_run_in_silence_with_its_iterations_saved(scene, tmp_path):
    """`python nerf_single.py ... | head -2`: once the reader has gone, the run saves where it is and
    stops with the code of SIGPIPE, writing nothing more, not even an error line."""
    cfg = tiny_config(scene, tmp_path / "out", n_iters=100_000, i_print=1, i_save=10**6)
    proc = start(cli_flags(cfg), tmp_path)
    wait_for_iterations(proc, 2)
    proc.stdout.close()
    assert proc.wait(timeout=60) == 128 + signal.SIGPIPE
    assert proc.stderr.read() == ""
    assert torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)["iter"] >= 2


@pytest.mark.parametrize("writer, ending", [("mimwrite", ".mp4"), ("imwrite", ".png")])
def test_a_video_or_image_is_written_whole_or_not_at_all(tmp_path, monkeypatch, writer, ending):
    """A writer that dies half-way leaves nothing at the path: it writes a temporary beside it, which
    keeps the ending the writer reads its format from, renamed over the path only once whole."""
    seen = []

    def dies_half_way(path, *args, **kwargs):
        seen.append(path)
        open(path, "wb").write(b"half a file")
        raise RuntimeError("killed half-way")

    monkeypatch.setattr(ns.imageio, writer, dies_half_way)
    path = str(tmp_path / f"out{ending}")
    with pytest.raises(RuntimeError, match="half-way"):
        if writer == "mimwrite":
            ns.save_video(path, [np.zeros((4, 4, 3), np.uint8)] * 2, 5)
        else:
            ns.save_image(path, torch.zeros(4, 4, 3))
    assert seen[0] != path and seen[0].endswith(ending) and os.path.dirname(seen[0]) == str(tmp_path)
    assert os.listdir(tmp_path) == []


def test_a_bug_is_its_traceback_and_exit_code_3_after_the_iterations_are_saved(scene, tmp_path, monkeypatch, capsys):
    """An exception none of ours in a step's forward pass: the iterations reached are saved, then it
    is raised with its traceback, and the exit code (3) tells it from a stopped run (1)."""
    render, calls = ns.render_batch, []

    def buggy(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise ZeroDivisionError("a bug")
        return render(*args, **kwargs)

    monkeypatch.setattr(ns, "render_batch", buggy)
    cfg = tiny_config(scene, tmp_path / "out", n_iters=10, i_save=100)
    assert ns.main(["train", *cli_flags(cfg)]) == runtime.BUG == 3
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.strip().endswith("ZeroDivisionError: a bug"), err
    assert torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)["iter"] == 2


def test_a_long_run_on_a_cpu_says_after_10_steps_how_long_it_will_take(scene, tmp_path, monkeypatch, capsys):
    """After the first 10 steps on a CPU: the expected time of the run, where it is over an hour, and
    --preset cpu; a run of a few minutes says nothing."""
    say, calls = ns.log_expected_time, []
    monkeypatch.setattr(ns, "log_expected_time", lambda run, steps, seconds: calls.append((run.it, steps, seconds)))
    ns.train(tiny_config(scene, tmp_path / "out", n_iters=14))
    assert [(it, steps) for it, steps, _ in calls] == [(10, 10)] and calls[0][2] > 0
    capsys.readouterr()
    for budget, says in ((0.0, "the rest of the run would take 11.1 hours; --preset cpu"), (600.0, None)):
        run = types.SimpleNamespace(cfg=ns.Config(n_iters=200_000, time_budget=budget), it=10, train_time=2.0)
        say(run, 10, 2.0)
        out = capsys.readouterr().out
        assert (says in out and "0.20 s a step on this CPU" in out) if says else out == "", out


def test_out_of_memory_in_a_step_saves_and_says_what_to_lower(scene, tmp_path, monkeypatch, capsys):
    step = ns.train_step

    def oom_at_5(run, i):
        if i == 4:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")
        return step(run, i)

    monkeypatch.setattr(ns, "train_step", oom_at_5)
    cfg = tiny_config(scene, tmp_path / "out", n_iters=10, i_save=100)
    assert ns.main(["train", *cli_flags(cfg)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "out of memory: lower --batch_rays (now 64)" in err[0], err
    assert torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)["iter"] == 4
