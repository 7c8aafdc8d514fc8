"""No run is lost or silently wrong: signals save and resume exactly, kill -9 at any moment
leaves a loadable checkpoint, runs are never overwritten, moved runs resume where they are,
a full disk or a failing evaluation is one line with the last checkpoint intact. These run
the real program in subprocesses on tiny scenes."""
import errno
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

import nerf_single as ns
from conftest import ROOT, tiny_config, write_scene


def cli(cfg, **changes):
    """The command-line flags that make cfg (with changes)."""
    return [a for k, v in {**vars(cfg), **changes}.items() for a in (f"--{k}", str(v))]


def start(args, cwd):
    return subprocess.Popen([sys.executable, os.path.join(ROOT, "nerf_single.py"), "train", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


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


def snapshot(root):
    return {os.path.relpath(os.path.join(d, f), root): hashlib.sha256(open(os.path.join(d, f), "rb").read()).hexdigest()
            for d, _, files in os.walk(root) for f in files}


@pytest.fixture
def scene(tmp_path):
    write_scene(tmp_path / "scene")
    return tmp_path / "scene"


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_saves_the_iteration_reached_and_the_run_resumes_to_the_end(scene, tmp_path, sig, code):
    cfg = tiny_config(scene, tmp_path / "out", n_iters=100_000, i_print=1, i_save=10 ** 6)
    proc = start(cli(cfg), tmp_path)
    wait_for_iterations(proc, 5)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    run = tmp_path / "out" / "run"
    state = torch.load(run / "latest.pt", weights_only=True)
    reached = state["iter"]
    assert reached >= 5 and (run / f"ckpt_{reached:06d}.pt").exists()
    assert err.strip().splitlines()[-1] == (f"stopped: {signal.Signals(sig).name} at iteration {reached}; {run}/latest.pt "
                                            f"holds iteration {reached}: resume with python nerf_single.py train "
                                            f"--resume {run}/latest.pt")
    assert not [f for f in os.listdir(run) if f.endswith(".tmp")]
    p = subprocess.run([sys.executable, os.path.join(ROOT, "nerf_single.py"), "train", "--resume", str(run / "latest.pt"),
                        "--n_iters", str(reached + 5)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert torch.load(run / "latest.pt", weights_only=True)["iter"] == reached + 5
    assert logged_iterations(run) == list(range(1, reached + 6))       # each iteration once


def test_kill_9_at_random_moments_never_loses_the_run(scene, tmp_path):
    """A run that saves every iteration, killed with SIGKILL once during start-up and at five
    random moments of training, and resumed after each: latest.pt always loads, and the run
    ends complete with every iteration logged once."""
    cfg = tiny_config(scene, tmp_path / "out", n_iters=400, i_print=1, i_save=1)
    run, latest = tmp_path / "out" / "run", tmp_path / "out" / "run" / "latest.pt"
    moments, reached = random.Random(0), []
    for kill in range(7):
        proc = start(["--resume", str(latest)] if latest.exists() else cli(cfg), tmp_path)
        if kill == 6:
            _, err = proc.communicate(timeout=120)
            assert proc.returncode == 0, err
            break
        if kill:
            wait_for_iterations(proc, 1)
            time.sleep(moments.uniform(0.0, 0.4))
        else:
            time.sleep(1.0)                                          # still starting: no checkpoint yet
        proc.kill()
        proc.communicate()
        if latest.exists():
            reached.append(torch.load(latest, weights_only=True)["iter"])
    assert len(set(reached)) == 5 and reached == sorted(reached), reached   # each kill landed further on
    assert torch.load(latest, weights_only=True)["iter"] == 400
    assert logged_iterations(run) == list(range(1, 401))
    assert not [f for f in os.listdir(run) if f.endswith(".tmp")]


def test_a_new_run_into_a_folder_that_holds_one_is_refused_and_changes_nothing(scene, tmp_path, capsys):
    cfg = tiny_config(scene, tmp_path / "out", n_iters=4, i_save=2)
    ns.train(cfg)
    before = snapshot(tmp_path / "out")
    assert ns.main(["train", *cli(cfg, n_iters=8)]) == 2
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

    def full_disk(obj, f):
        calls.append(1)
        if len(calls) == 2:    # the second checkpoint: half written, then the disk is full
            f.write(b"\0" * 100)
            raise OSError(errno.ENOSPC, "No space left on device")
        save(obj, f)
    monkeypatch.setattr(torch, "save", full_disk)
    assert ns.main(["train", *cli(cfg)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    run = tmp_path / "out" / "run"
    assert len(err) == 1 and err[0].startswith("error: training stopped: iteration 4: cannot write"), err
    assert "No space left on device" in err[0] and f"{run}/latest.pt holds iteration 2" in err[0]
    assert torch.load(run / "latest.pt", weights_only=True)["iter"] == 2
    assert sorted(os.listdir(run)) == ["ckpt_000002.pt", "latest.pt", "metrics.jsonl"]   # no temporary left


@pytest.mark.parametrize("fails", ["log_holdout", "save_video"])
def test_a_failing_evaluation_or_video_at_the_end_keeps_the_final_checkpoint(scene, tmp_path, monkeypatch, capsys, fails):
    def broken(*args, **kwargs):
        raise RuntimeError("broken on purpose")
    monkeypatch.setattr(ns, fails, broken)
    cfg = tiny_config(scene, tmp_path / "out", n_iters=6, i_save=4)
    assert ns.main(["train", *cli(cfg)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    what = {"log_holdout": "the val evaluation", "save_video": "the video"}[fails]
    assert len(err) == 1 and f"iteration 6: {what} failed (RuntimeError: broken on purpose)" in err[0], err
    assert torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)["iter"] == 6


def test_out_of_memory_in_a_step_saves_and_says_what_to_lower(scene, tmp_path, monkeypatch, capsys):
    step = ns.train_step

    def oom_at_5(run, i):
        if i == 4:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")
        return step(run, i)
    monkeypatch.setattr(ns, "train_step", oom_at_5)
    cfg = tiny_config(scene, tmp_path / "out", n_iters=10, i_save=100)
    assert ns.main(["train", *cli(cfg)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "out of memory: lower --batch_rays (now 64)" in err[0], err
    assert torch.load(tmp_path / "out" / "run" / "latest.pt", weights_only=True)["iter"] == 4
