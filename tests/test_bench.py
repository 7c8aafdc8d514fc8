"""bench.py: each configuration's row, its ratios to the first's; the configurations in turn."""

import argparse
import json
import os
import subprocess
import sys

import pytest

import bench


def result(rays_per_s, mem, tested=True):
    r = {"overrides": {"N_coarse": 12, "N_fine": 24}, "iters": 900, "rays_per_s": rays_per_s}
    r["peak_step_mem_mib_4096"] = mem
    if tested:
        r.update(test_psnr=27.125, test_ssim=0.9004, render_s_per_image=0.5)
    return r


def test_a_row_gives_ratios_to_the_first_configuration():
    base = result(1000.0, 800.0) | {"render_s_per_image": 4.0}
    row = bench.report_row("occupancy", result(3000.0, 200.0), base)
    assert row == "| occupancy | 12+24 | 900 | 3000 (3.00x) | 0.50 (8.0x faster) | 200 MiB (0.25x) | 27.12 dB | 0.900 |"


def test_a_row_without_test_scores_leaves_render_and_scores_blank():
    """--no_test: no render time or test score to report, and no error for their absence (there was one)."""
    row = bench.report_row("variant", result(500.0, 400.0, tested=False), result(1000.0, 800.0, tested=False))
    assert row == "| variant | 12+24 | 900 | 500 (0.50x) | - | 400 MiB (0.50x) | - | - |"


def test_a_row_takes_the_render_speed_measured_in_turn_where_there_is_one():
    base = result(1000.0, 800.0) | {"render_s_per_image": 4.0, "render_s_in_turn": 3.0, "render_speedup_in_turn": 1.0}
    r = result(3000.0, 200.0) | {"render_s_in_turn": 0.25, "render_speedup_in_turn": 11.5}
    assert "| 0.25 (11.5x faster) |" in bench.report_row("occupancy", r, base)


def test_stops_are_the_marks_and_the_ends_of_the_turns_below_the_budget_then_the_budget():
    assert bench.stops(600.0, [], 0) == [600.0]
    assert bench.stops(600.0, [60.0, 600.0, 900.0], 0) == [60.0, 600.0]
    assert bench.stops(600.0, [60.0], 250.0) == [60.0, 250.0, 500.0, 600.0]
    assert bench.stops(600.0, [200.0], 200.0) == [200.0, 400.0, 600.0]


def test_configurations_render_in_turn_view_by_view_and_speed_ups_are_the_median_of_the_views_ratios():
    """From the third view on every render takes 4x as long (the machine slowed): the renders alternate, and each
    view's ratio, so the median speed-up, stays 4 while the seconds change 4x."""
    calls, now = [], [0.0]

    def renderer(name, cost):
        def render(k):
            calls.append((name, k))
            now[0] += cost * (4.0 if k >= 2 else 1.0)

        return render

    seconds = bench.in_turn({"slow": renderer("slow", 1.0), "fast": renderer("fast", 0.25)}, range(5), lambda: now[0])
    assert calls == [(name, k) for k in range(5) for name in ("slow", "fast")]
    assert seconds == {"slow": [1.0, 1.0, 4.0, 4.0, 4.0], "fast": [0.25, 0.25, 1.0, 1.0, 1.0]}
    assert bench.paired(seconds) == {"slow": (4.0, 1.0), "fast": (1.0, 4.0)}


def test_configurations_train_their_turns_in_order_each_resuming_where_it_stopped(tmp_path, monkeypatch):
    """Two configurations, 500 s in turns of 200 with a time mark at 100 (no final test): each stop runs both before
    the next; each run after its first resumes its own checkpoint; the mark and the end are the time budget's, scored
    at the mark; a turn's end is a stop after the turn's seconds, the time budget left at the whole budget."""
    ran = []

    def fake_run(cmd, seconds=None):
        name, budget = cmd[cmd.index("--run_name") + 1], float(cmd[cmd.index("--time_budget") + 1])
        resume = cmd[cmd.index("--resume") + 1] if "--resume" in cmd else None
        ran.append((name, budget, seconds, resume))
        with open(os.path.join(tmp_path, name, "metrics.jsonl"), "a") as f:
            f.write(json.dumps({"iter": len(ran), "time": 100.0 * len(ran), "loss": 0.1, "val_psnr": 20.0}) + "\n")

    def run(cmd, **kw):
        if "--probe" in cmd:
            return subprocess.CompletedProcess(cmd, 0, stdout="12.5\n")
        return fake_run(cmd)

    scored = []
    monkeypatch.setattr(bench.subprocess, "run", run)
    monkeypatch.setattr(bench, "train_turn", lambda cmd, log, seconds: fake_run(cmd, seconds))
    monkeypatch.setattr(
        bench.ns, "run_eval", lambda ckpt: scored.append(ckpt) or {"iter": 7, "psnr": 21.0, "ssim": 0.8}
    )
    args = argparse.Namespace(
        every=100, scene_dir="s", res=8, budget=500.0, out=str(tmp_path), device="cpu", holdout="val",
        marks=[100.0], turns=200.0, no_test=True,
    )  # fmt: skip
    results = bench.run_configs({"a": {"batch_rays": 10}, "b": {}}, args)
    latest = {n: os.path.join(tmp_path, n, "latest.pt") for n in "ab"}
    stops = [(100.0, None), (500.0, 100.0), (500.0, 200.0), (500.0, None)]  # (time budget, turn seconds)
    assert ran == [(n, b, t, latest[n] if k else None) for k, (b, t) in enumerate(stops) for n in "ab"]
    assert results["a"]["rays_per_s"] == 7 * 10 / 700.0 and results["b"]["rays_per_s"] == 8 * 4096 / 800.0
    assert results["a"]["peak_step_mem_mib_4096"] == 12.5
    assert scored == [latest["a"], latest["b"]]  # at the mark only: no final test with no_test
    assert results["b"]["marks"] == [{"seconds": 100.0, "iter": 7, "test_psnr": 21.0, "test_ssim": 0.8}]


PRETEND = """
import signal, sys, time
signal.signal(signal.SIGINT, lambda *a: sys.exit(130))  # as nerf_single.py's runs end on Ctrl-C
print("starting"); time.sleep(0.3); print("mini-NeRF | built", flush=True)
time.sleep(float(sys.argv[1])); print("too late"); sys.exit(int(sys.argv[2]))
"""


def test_a_turn_is_stopped_as_ctrl_c_would_its_seconds_after_the_run_is_built(tmp_path):
    log = tmp_path / "log"
    with open(log, "w") as f:
        bench.train_turn([sys.executable, "-c", PRETEND, "60", "0"], f, 0.2)
    assert log.read_text() == "starting\nmini-NeRF | built\n"  # stopped 0.2 s after it was built, not 60
    with open(log, "w") as f:  # a run that ends by itself before the turn's end (its n_iters) is no failure
        bench.train_turn([sys.executable, "-c", PRETEND, "0", "0"], f, 30.0)
    assert log.read_text().endswith("too late\n")
    with open(log, "w") as f, pytest.raises(subprocess.CalledProcessError):  # one that fails is one
        bench.train_turn([sys.executable, "-c", PRETEND, "0", "2"], f, 30.0)


def test_a_config_named_with_changes_is_that_config_changed(tmp_path, monkeypatch):
    """--configs cpu,cpu+occ_warmup=128: the preset and the preset with one change, side by side; --set on top of
    both; a change that is no Config field is an error."""
    seen = {}
    monkeypatch.setattr(bench, "run_configs", lambda configs, args: seen.update(configs) or {})
    monkeypatch.setattr(bench, "write_report", lambda results, args: None)
    argv = ["bench.py", "--out", str(tmp_path), "--configs", "cpu,cpu+occ_warmup=128+W=64", "--set", "lr=1e-3"]
    monkeypatch.setattr(sys, "argv", argv)
    bench.main()
    cpu = {**bench.CONFIGS["cpu"], "lr": 1e-3}
    assert seen == {"cpu+lr=0.001": cpu, "cpu+occ_warmup=128+W=64+lr=0.001": {**cpu, "occ_warmup": 128, "W": 64}}
    monkeypatch.setattr(sys, "argv", ["bench.py", "--out", str(tmp_path), "--configs", "cpu+warmup=128"])
    with pytest.raises(SystemExit) as stop:
        bench.main()
    assert stop.value.code == 2
