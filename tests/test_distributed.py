"""Training on several processes with torchrun and DistributedDataParallel, run here as 2 CPU
processes with gloo: the gradients of a step equal one process's on the whole batch, the
occupancy grids stay identical, checkpoints move between 1 and 2 processes, and nothing
hangs (every launch has a timeout)."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

import nerf_single as ns
import runtime
from conftest import ROOT, cli_flags, deterministic_samples, fixed_grid, step_config, tiny_config
from data.builtin import prepare as builtin

TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]


def torchrun(*args, cwd, timeout=120):
    return subprocess.run(
        [*TORCHRUN, *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )


def launch_log(p):
    """What a launch said, without the launcher's own traceback and warnings, which would bury it."""
    ours = [line for line in p.stderr.splitlines() if not line.startswith(("W1", "E1", "I1"))]
    cut = next((k for k, line in enumerate(ours) if "torch/distributed/run.py" in line), len(ours))
    return "\n".join(ours[: max(cut - 3, 0)] or ours)[-8000:]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return builtin.write_scene(str(tmp_path_factory.mktemp("scene")), 16, splits={"train": 4, "val": 2, "test": 2})


@pytest.fixture(scope="module")
def launched(scene, tmp_path_factory):
    """The folder of tests/ddp_worker.py's `all` launch: its steps, grids and failures."""
    out = tmp_path_factory.mktemp("ddp")
    p = torchrun(os.path.join(ROOT, "tests", "ddp_worker.py"), "all", str(out), str(scene), cwd=out)
    return out, p


def saved(launched, name):
    """Each process's OUT/<name>_rank<r>.pt of the launch, which must have ended well."""
    out, p = launched
    assert p.returncode == 0, launch_log(p)
    return [torch.load(out / f"{name}_rank{r}.pt", weights_only=True) for r in range(2)]


def single_process_step(scene, out, sampler, monkeypatch, empty=False):
    """The same step on one process, given the whole batch (its second half missing the scene box,
    as the second process's half in the empty mode)."""
    monkeypatch.setattr(ns, "stratified", ns.stratified)  # undone after the test
    monkeypatch.setattr(ns, "sample_pdf", ns.sample_pdf)
    deterministic_samples()
    cfg = step_config(scene, out, sampler)
    run = ns.Run(cfg)
    cfg = run.cfg  # with what the scene decided
    if run.grid is not None:
        run.grid.occupied = fixed_grid(cfg)
    torch.manual_seed(123)
    rays_o, rays_d, target, alpha = ns.sample_batch(run.train_views, cfg.batch_rays, run.device)
    if empty:
        half = cfg.batch_rays // 2
        rays_o, rays_d = rays_o.clone(), rays_d.clone()
        rays_o[half:], rays_d[half:] = 5.0, 1.0
    monkeypatch.setattr(ns, "sample_batch", lambda *a, **k: (rays_o, rays_d, target, alpha))
    ns.train_step(run, 0)
    return run


def assert_steps_like_one_process(ranks, run):
    for name, p in run.model.named_parameters():
        for r in ranks:  # the averaged gradient is the whole batch's
            torch.testing.assert_close(r["grads"][name], p.grad, rtol=1e-5, atol=1e-9)
            torch.testing.assert_close(r["params"][name], p.detach(), rtol=1e-6, atol=1e-9)
        assert torch.equal(ranks[0]["grads"][name], ranks[1]["grads"][name])
    assert any(p.grad.abs().max() > 1e-4 for p in run.model.parameters())


@pytest.mark.parametrize("sampler", ["uniform", "occupancy"])
def test_two_processes_with_half_a_batch_each_step_like_one_with_all_of_it(
    launched, scene, tmp_path, monkeypatch, sampler
):
    """Each process asks sample_batch for its share, batch_rays / 2 (a step asking each for the whole
    batch_rays would train on twice the batch), and the two halves step like the whole on one."""
    run = single_process_step(scene, tmp_path, sampler, monkeypatch)
    ranks = saved(launched, sampler)
    assert [r["asked"] for r in ranks] == [[run.cfg.batch_rays // 2]] * 2
    assert ranks[0]["loss"] != ranks[1]["loss"]  # each process saw other rays ...
    assert_steps_like_one_process(ranks, run)  # ... yet they step as one


def test_the_grids_of_the_processes_are_identical_after_several_updates(launched):
    a, b = saved(launched, "grid")
    assert all(torch.equal(a[k], b[k]) for k in ns.OccupancyGrid.STATE)  # density, mask and record
    assert (a["density"] > 0).any() and not a["occupied"].all()


def test_a_process_with_no_occupied_sample_steps_as_one_process_given_both_halves(
    launched, scene, tmp_path, monkeypatch
):
    """The second process's rays all miss the box: it still runs the network (on padding), so DDP's
    all-reduce sees every weight, and the step equals one process's on the whole batch (a process
    that skipped its network would hang or, with unused weights allowed, average in nothing)."""
    ranks = saved(launched, "empty")
    assert_steps_like_one_process(ranks, single_process_step(scene, tmp_path / "one", "occupancy", monkeypatch, True))


def iterations_logged(run):
    return [r["iter"] for r in map(json.loads, open(os.path.join(run, "metrics.jsonl"))) if "loss" in r]


def tiny_flags(**kw):
    """A tiny occupancy run of the built-in scene into checkpoints/<run_name or builtin>."""
    settings = dict(res=16, batch_rays=128, testskip=20, i_print=1, i_save=4, occ_res=16, occ_warmup=2, occ_every=2)
    return cli_flags(
        tiny_config("builtin", "checkpoints", **{**settings, "sampler": "occupancy", "run_name": "", **kw})
    )


def test_torchrun_trains_saves_once_and_checkpoints_move_between_process_counts(tmp_path, monkeypatch):
    p = torchrun(os.path.join(ROOT, "nerf_single.py"), "train", *tiny_flags(n_iters=8, run_name="two"), cwd=tmp_path)
    assert p.returncode == 0, launch_log(p)
    two = tmp_path / "checkpoints" / "two"
    assert sorted(os.listdir(two)) == [
        "ckpt_000004.pt",
        "ckpt_000008.pt",
        "latest.pt",
        "metrics.jsonl",
        "video_000008.mp4",
    ]
    assert iterations_logged(two) == list(range(1, 9))
    assert [line[:11] for line in p.stdout.splitlines() if line.startswith("iter ") and "| VAL" not in line] == [
        f"iter {k:06d}" for k in range(1, 9)
    ]  # one log, not one per process
    assert len(torch.load(two / "latest.pt", weights_only=True)["rng"]) == 2
    # the 2-process checkpoint resumes on 1 process (this one), and evaluates alike on 1 and on 2
    monkeypatch.chdir(tmp_path)
    assert ns.main(["train", "--resume", str(two / "latest.pt"), "--n_iters", "10"]) == 0
    assert torch.load(two / "latest.pt", weights_only=True)["iter"] == 10 and iterations_logged(two) == list(
        range(1, 11)
    )
    # 4 views, so that 2 processes' shares come back in the views' order only if they are interleaved
    r1 = ns.run_eval(str(two / "latest.pt"), {"testskip": 13})
    eval_two = ["eval", "--checkpoint", str(two / "latest.pt"), "--testskip", "13"]
    p = torchrun(os.path.join(ROOT, "nerf_single.py"), *eval_two, cwd=tmp_path)
    assert p.returncode == 0, launch_log(p)
    r2 = json.load(open(two / "eval_000010_2" / "results.json"))  # the second evaluation's folder: none overwrites
    assert [v["view"] for v in r2["views"]] == [v["view"] for v in r1["views"]] == [0, 13, 26, 39]
    assert r2["psnr"] == pytest.approx(r1["psnr"], abs=1e-4)


def test_a_failure_of_one_process_stops_both_with_one_line_and_a_checkpoint_they_write_together(launched):
    """Out of memory in a step, an evaluation that fails, non-finite density and a non-finite loss,
    each raised in the second process alone: both processes stop at the same point within seconds,
    exit 1, the first says in one line which process failed and why, and the iterations reached are
    saved by both together (not for non-finite numbers: nothing of them is saved)."""
    out, p = launched
    assert p.returncode == 0, launch_log(p)
    ranks = [json.load(open(out / f"failures_rank{r}.json")) for r in range(2)]
    errors = [line for line in p.stderr.splitlines() if line.startswith("error:")]
    assert "Traceback" not in p.stderr, launch_log(p)
    want = {  # run: (what the line says, the iteration latest.pt holds)
        "step-oom": (
            "iteration 2: a training step failed on process 1 (out of memory: lower --batch_rays (now 256))",
            2,
        ),
        "eval-broken": ("iteration 4: the val evaluation failed on process 1 (RuntimeError: broken on purpose)", 4),
        "nan-density": ("iteration 3: a training step failed on process 1: the network's density is not finite", 2),
        "nan-loss": ("iteration 3: the loss of another process is not finite", 2),
    }
    for name, (says, holds) in want.items():
        assert [r[name]["rc"] for r in ranks] == [1, 1] and max(r[name]["seconds"] for r in ranks) < 60, name
        assert len([e for e in errors if f"/{name}/" in e or says in e]) == 1, (name, errors)
        assert any(e.startswith(f"error: training stopped: {says}") for e in errors), (name, errors)
        assert torch.load(out / name / "latest.pt", weights_only=True)["iter"] == holds, name
    assert len(errors) == len(want), errors


def test_a_process_failing_where_no_agreement_reaches_it_ends_both_and_the_checkpoint_loads(scene, tmp_path):
    """Out of memory in the second process's backward pass, while the first waits in the gradients'
    all-reduce: the second says so in one line and ends, the first follows within seconds (not at
    the 30-minute collective timeout), and the last checkpoint on disk is whole."""
    t0 = time.time()
    p = torchrun(os.path.join(ROOT, "tests", "ddp_worker.py"), "lost", str(tmp_path), str(scene), cwd=tmp_path)
    assert p.returncode != 0 and time.time() - t0 < 60, launch_log(p)
    errors = [line for line in p.stderr.splitlines() if line.startswith("error:")]
    failing = [e for e in errors if e.startswith("error: process 1: training stopped: iteration 2: a training step")]
    assert len(failing) == 1 and "out of memory: lower --batch_rays" in failing[0], errors
    assert torch.load(tmp_path / "lost" / "latest.pt", weights_only=True)["iter"] == 2


def test_sigterm_to_the_launcher_stops_every_process_with_a_checkpoint(tmp_path):
    proc = subprocess.Popen(
        [*TORCHRUN, os.path.join(ROOT, "nerf_single.py"), "train", *tiny_flags(n_iters=10**6)],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    seen, deadline = 0, time.time() + 90
    while seen < 3 and time.time() < deadline:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()[-3000:]
        seen += line.startswith("iter ")
    t0 = time.time()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert time.time() - t0 < 30, "the processes took too long to stop"
    run = tmp_path / "checkpoints" / "builtin"
    reached = torch.load(run / "latest.pt", weights_only=True)["iter"]
    assert reached >= 3 and f"stopped: SIGTERM at iteration {reached}" in err, err[-3000:]
    assert iterations_logged(run) == list(range(1, reached + 1))
    assert not [f for f in os.listdir(run) if ".tmp" in f]


def test_work_shared_against_a_clock_comes_back_in_order_whatever_each_process_finished(monkeypatch):
    """shared(items, fn, until) on the first of 2 processes whose second stopped its share (1, 3, 5, 7) after one
    item, its first after three (0, 2, 4: the next, at 3 s an item, would end past the 10 s): the items done, in
    their order, on both."""
    now = [0.0]

    def fn(x):
        now[0] += 3.0
        return f"done {x}"

    monkeypatch.setattr(runtime, "time", type("clock", (), {"monotonic": staticmethod(lambda: now[0])}))
    monkeypatch.setattr(runtime, "rank", lambda: 0)
    monkeypatch.setattr(runtime, "world_size", lambda: 2)
    monkeypatch.setattr(runtime, "gathered", lambda mine: [mine, (["done 1"], None)])
    assert runtime.shared(list(range(8)), fn, until=10.0) == ["done 0", "done 1", "done 2", "done 4"]
    theirs = (["done 1", "done 3", "done 5", "done 7"], None)
    monkeypatch.setattr(runtime, "gathered", lambda mine: [mine, theirs])
    assert runtime.shared(list(range(8)), fn) == [f"done {x}" for x in range(8)]  # no clock: every share whole
