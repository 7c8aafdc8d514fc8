"""Speed against error: configurations trained side by side, each for the same wall-clock
budget on the same scene and resolution, then measured and compared.

    python bench.py --scene_dir data/nerf_synthetic/lego --out bench            # the CPU comparison
    python bench.py --configs paper-uniform,paper-occupancy --budget 1200        # the paper's network
    python bench.py --growth --out bench/growth                                 # cost against size
    python bench.py --processes --out bench/processes                           # 1 process against 2
    python bench.py --device cuda --res 400 --configs paper-uniform,paper-occupancy --budget 600
    python bench.py --configs occupancy-bf16 --set lr=2e-3 --no_test --out bench/choose   # a variant
    python bench.py --configs cpu,cpu+occ_warmup=128 --turns 60 --out bench/warmup        # a preset against a change
    python bench.py --gpu_check --out bench/gpu     # on an NVIDIA GPU: the whole program, in under 10 minutes
    python bench.py --viewer --budget 240 --out bench/viewer   # the browser viewer's cost to training, its frame rate

Each configuration is a plain `nerf_single.py train` in its own process, scoring the views
of --holdout during training (val, where settings are chosen; test for a run that only
reports); after training, `eval` scores the test views once, for the final table
(--no_test leaves that out, for choosing), and the final checkpoints render test views in turn,
view by view, for the render speed. --turns S trains the configurations in turns of S seconds
each (a run stops and resumes where it stopped), so that a drift in the machine's speed falls on
all of them alike. A second process measures the peak memory of a training step at 4096 rays
from the final checkpoint. Writes bench.json, bench.md and
psnr_vs_time.png (the plot needs matplotlib, an optional dependency of this script alone)
into --out. On CUDA and MPS the training clock is read after synchronising the device.

--gpu_check runs the whole program on a GPU (gpu_check): lego at 400x400, both samplers with the
paper's network for --budget seconds each (150 unless given), eval, render and mesh.py on the
occupancy run, and 2 processes under torchrun where there are 2 GPUs; one gpu_check.json of rays/s,
s/image, test PSNR and peak memory.
"""

import argparse
import contextlib
import functools
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import imageio.v2 as imageio

import nerf_single as ns

HERE = os.path.dirname(os.path.abspath(__file__))

SMALL = dict(W=128, N_coarse=32, N_fine=64, batch_rays=1024, warmup_iters=100, precrop_iters=100)
CONFIGS = {  # name: Config overrides; every run also gets the scene, resolution, budget and device
    "uniform-fp32": dict(SMALL, sampler="uniform", precision="fp32"),
    "uniform-bf16": dict(SMALL, sampler="uniform", precision="bf16"),
    # the sampler alone changed: the occupancy sampler puts its 12 + 24 samples into occupied space only
    "occupancy-bf16": dict(SMALL, sampler="occupancy", precision="bf16", N_coarse=12, N_fine=24),
    # --preset cpu and --preset capture-cpu: the settings chosen on val
    **{
        name: {
            k: v
            for k, v in ns.PRESETS[name].items()
            if k not in ("time_budget", "res", "device", "n_iters") and not k.startswith("i_")
        }  # fmt: skip
        for name in ("cpu", "capture-cpu")
    },
    "paper-uniform": dict(sampler="uniform"),  # python nerf_single.py, with the paper's sampler
    "paper-occupancy": dict(sampler="occupancy"),  # python nerf_single.py
}
# a capture in each of its spaces: capture-cpu leaves it to the scene (contracted, unless it faces forward)
CONFIGS.update({f"capture-cpu-{space}": dict(CONFIGS["capture-cpu"], scene_space=space) for space in ("box", "ndc")})
DEFAULT = ["uniform-fp32", "uniform-bf16", "occupancy-bf16", "cpu"]
TURN_VIEWS = 2  # the render speed is taken on one test view in 2, the configurations in turn
# testskip 0: the scene's; end_share 0: the last held-out score is of every view, however long it takes
RUN = dict(i_print=50, i_save=10**9, i_video=10**9, testskip=0, n_iters=10**7, end_share=0.0)


def run_configs(configs, args):
    """Train the configurations (name: Config overrides) for the same budget, then score each final checkpoint on the
    test views. With --turns they train turns of that many seconds each, in order, until each has had the budget: a
    drift in the machine's speed (another program, the heat) then falls on all alike, not on whichever ran last."""
    runs = {name: run_settings(name, overrides, args) for name, overrides in configs.items()}
    marks, times = {name: [] for name in runs}, stops(args.budget, args.marks, args.turns)
    for k, until in enumerate(times):
        for name, settings in runs.items():
            # a run stops at a time mark, where its test views are scored, and at its budget by the time budget; at a
            # turn's end as Ctrl-C stops it (the time budget would also score and film it). It resumes where it
            # stopped, with its random states: the run after a stop is the one an unbroken run would have been
            ckpt, exact = os.path.join(args.out, name, "latest.pt"), until in args.marks or until == args.budget
            resume = ["--resume", ckpt] if k else []
            cmd = [sys.executable, os.path.join(HERE, "nerf_single.py"), "train", *resume]
            cmd += flags({**settings, "time_budget": until if exact else args.budget})
            print(f"== {name}: {' '.join(cmd[2:])}", flush=True)
            with open(os.path.join(args.out, name, "train.log"), "a") as log:
                if exact:
                    subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True)
                else:
                    train_turn(cmd, log, until - (times[k - 1] if k else 0.0))
            if until in args.marks and until < args.budget:
                test = ns.run_eval(ckpt)
                mark = {"seconds": until, "iter": test["iter"], "test_psnr": test["psnr"], "test_ssim": test["ssim"]}
                marks[name].append(mark)
    return {name: run_result(name, configs[name], marks[name], args) for name in runs}


def train_turn(cmd, log, seconds):
    """Run `cmd`, a training run, for about `seconds` of training (its start-up not counted), then stop it as Ctrl-C
    would: it ends its step, saves and exits (130). Its output goes to the file `log`."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    timer = threading.Timer(seconds, proc.send_signal, [signal.SIGINT])
    for line in proc.stdout:
        log.write(line)
        if line.startswith("mini-NeRF |"):  # the run's first line: it is built and starts training
            timer.start()
    timer.cancel()
    if proc.wait() not in (0, 128 + signal.SIGINT):  # 0: it reached its n_iters first
        raise subprocess.CalledProcessError(proc.returncode, cmd)


def stops(budget, marks, turns):
    """The training seconds at which every run stops and resumes: its time marks, the ends of its turns, its budget."""
    ends = [turns * k for k in range(1, math.ceil(budget / turns))] if turns else []
    return sorted({*(m for m in [*marks, *ends] if m < budget), budget})


def run_settings(name, overrides, args):
    """A configuration's settings for `nerf_single.py train`, in its new run folder."""
    settings = {  # --set may change RUN's (n_iters: a run to an iteration count)
        **RUN,
        **overrides,
        "i_test": args.every,
        "scene_dir": args.scene_dir,
        "res": args.res,
        "time_budget": args.budget,
        "out_dir": args.out,
        "run_name": name,
        "device": args.device,
        "holdout": args.holdout,
    }
    run = os.path.join(args.out, name)
    if os.path.exists(os.path.join(run, "latest.pt")):
        raise SystemExit(f"{run} holds a run already: give another --out")
    os.makedirs(run, exist_ok=True)
    return settings


def run_result(name, overrides, marks, args):
    """A trained configuration's figures: speed and curve from its metrics, step memory, test scores."""
    ckpt = os.path.join(args.out, name, "latest.pt")
    records = [json.loads(line) for line in open(os.path.join(args.out, name, "metrics.jsonl"))]
    train = [r for r in records if "loss" in r]
    curve = [r for r in records if f"{args.holdout}_psnr" in r]
    result = {
        "overrides": overrides,
        "device": args.device,
        "iters": train[-1]["iter"],
        "train_seconds": train[-1]["time"],
        "rays_per_s": train[-1]["iter"] * overrides.get("batch_rays", 4096) / train[-1]["time"],
        "holdout": args.holdout,
        "curve": [[r["time"], r[f"{args.holdout}_psnr"]] for r in curve],
        "curve_iters": [[r["iter"], r[f"{args.holdout}_psnr"]] for r in curve],
        "marks": marks,
    }
    mem = subprocess.run([sys.executable, __file__, "--probe", ckpt], capture_output=True, text=True, check=True)
    result["peak_step_mem_mib_4096"] = float(mem.stdout.strip().splitlines()[-1])
    if not args.no_test:
        test = ns.run_eval(ckpt)
        result.update(test_psnr=test["psnr"], test_ssim=test["ssim"], render_s_per_image=test["seconds_per_image"])
    print(
        f"   {result['iters']} iterations, {result['rays_per_s']:.0f} rays/s, final {args.holdout} PSNR "
        f"{curve[-1][f'{args.holdout}_psnr']:.2f} dB"
        + (
            f", test PSNR {result['test_psnr']:.2f} dB, {result['render_s_per_image']:.2f} s/image"
            if not args.no_test
            else ""
        ),
        flush=True,
    )
    return result


def render_in_turn(results, args, every=TURN_VIEWS):
    """Render speed with the configurations in turn: each final checkpoint renders every `every`-th test view, view
    by view one configuration after another (the test scores' renders ran a configuration at a time), so that a drift
    in the machine's speed falls on all alike: the median seconds an image, the median of the views' speed-ups."""
    from data import scenes

    runs = {name: ns.restore(os.path.join(args.out, name, "latest.pt")) for name in results}
    first = next(iter(runs.values()))
    views = scenes.load_views(first.cfg, "test", skip=first.cfg.testskip)

    def render(r, k):
        ns.render_image(r.model, ns.view_camera(views.camera, k), views.poses[k].to(r.device), r.cfg, r.dtype, r.grid)
        ns.sync(r.device)

    renders = {name: functools.partial(render, r) for name, r in runs.items()}
    for name, (seconds, speedup) in paired(in_turn(renders, range(0, len(views.poses), every))).items():
        results[name].update(render_s_in_turn=seconds, render_speedup_in_turn=speedup)


def in_turn(renders, views, clock=time.perf_counter):
    """The seconds each of `renders` (name: function of a view) takes on each of `views`, in turn view by view."""
    seconds = {name: [] for name in renders}
    for k in views:
        for name, render in renders.items():
            t0 = clock()
            render(k)
            seconds[name].append(clock() - t0)
    return seconds


def paired(seconds):
    """name: (median seconds, median over the views of the first one's seconds / these), from in_turn's seconds."""
    base = next(iter(seconds.values()))
    return {
        name: (statistics.median(s), statistics.median(b / t for b, t in zip(base, s))) for name, s in seconds.items()
    }


def flags(settings):
    return [a for k, v in settings.items() for a in (f"--{k}", str(v))]


def probe_memory(path, batch_rays=4096, steps=2):
    """Peak memory (MiB) that training steps at `batch_rays` add on top of the loaded run."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=True)
    cfg = ns.Config(**{**state["config"], "batch_rays": batch_rays, "out_dir": tempfile.mkdtemp(), "run_name": "probe"})
    run = ns.Run(cfg)
    run.model.load_state_dict(state["model"])
    if run.grid is not None:
        run.grid.load_state_dict(state["grid"])
    ns.train_step(run, state["iter"])  # allocates Adam's state
    base = reset_peak(run.device)
    for k in range(steps):
        ns.train_step(run, state["iter"] + 1 + k)
    return (peak(run.device) - base) / 2**20


def reset_peak(device):
    """Start measuring peak memory; returns the bytes in use now (GPU memory on CUDA, the
    resident set elsewhere)."""
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        return torch.cuda.memory_allocated()
    with open("/proc/self/clear_refs", "w") as f:  # Linux: writing 5 resets the peak resident set (VmHWM)
        f.write("5")
    return vm("VmRSS")


def peak(device):
    import torch

    return torch.cuda.max_memory_allocated() if device.type == "cuda" else vm("VmHWM")


def vm(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"{field} not in /proc/self/status")


def probe_cost(res, W, sampler, grid_from, scene_dir, device, steps=8):
    """Train rays/s over `steps` steps (after two unmeasured ones), the peak memory they add
    and the seconds to render one test view, for one size. The occupancy sampler uses the
    grid of a trained run (the scene's, whatever the resolution); its network is untrained,
    so renders stop no ray early: every occupied sample is queried."""
    import torch

    base = CONFIGS["occupancy-bf16" if sampler == "occupancy" else "uniform-bf16"]
    cfg = ns.Config(
        **{
            **base,
            "res": res,
            "W": W,
            "scene_dir": scene_dir,
            "device": device,
            "out_dir": tempfile.mkdtemp(),
            "run_name": "cost",
        }
    )
    run = ns.Run(cfg)
    cfg = run.cfg  # with what the scene decided
    if run.grid is not None:
        run.grid.load_state_dict(torch.load(grid_from, map_location="cpu", weights_only=True)["grid"])
    for i in range(2):
        ns.train_step(run, 1000 + i)
    base_mem, t0 = reset_peak(run.device), time.perf_counter()
    for i in range(steps):
        ns.train_step(run, 1002 + i)
    ns.sync(run.device)
    rays_s = steps * cfg.batch_rays / (time.perf_counter() - t0)
    mem = (peak(run.device) - base_mem) / 2**20
    t0 = time.perf_counter()
    ns.render_image(
        run.model,
        ns.view_camera(run.holdout_views.camera, 0),
        run.holdout_views.poses[0].to(run.device),
        cfg,
        run.dtype,
        run.grid,
    )
    return {
        "res": res,
        "W": W,
        "sampler": sampler,
        "rays_per_s": rays_s,
        "step_mem_mib": mem,
        "render_s": time.perf_counter() - t0,
    }


def growth(args):
    """Cost against resolution (100, 200, 400) and width (128, 256), both samplers."""
    grid_from = os.path.join(args.out, "grid_run", "latest.pt")
    if not os.path.exists(grid_from):  # a trained grid for the occupancy sampler's measurements
        run_configs({"grid_run": CONFIGS["occupancy-bf16"]}, argparse.Namespace(**{**vars(args), "no_test": True}))
    rows = []
    for sampler in ("uniform", "occupancy"):
        for W in (128, 256):
            for res in (100, 200, 400):
                p = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--probe_cost",
                        str(res),
                        str(W),
                        sampler,
                        grid_from,
                        "--scene_dir",
                        args.scene_dir,
                        "--device",
                        args.device,
                    ],
                    capture_output=True,
                    text=True,
                    check=True,
                )
                rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
                print(
                    f"   {sampler} W={W} {res}px: {rows[-1]['rays_per_s']:.0f} rays/s, "
                    f"{rows[-1]['render_s']:.2f} s/image, {rows[-1]['step_mem_mib']:.0f} MiB",
                    flush=True,
                )
    with open(os.path.join(args.out, "growth.json"), "w") as f:
        json.dump(rows, f, indent=1)
    lines = [
        "| sampler | W | res | train rays/s | render s/image | step memory (1024 rays) |",
        "|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {r['sampler']} | {r['W']} | {r['res']} | {r['rays_per_s']:.0f} | {r['render_s']:.2f} | "
        f"{r['step_mem_mib']:.0f} MiB |"
        for r in rows
    ]
    with open(os.path.join(args.out, "growth.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(
        os.path.join(args.out, "growth.png"),
        "train rays/s and render s/image against image width",
        [
            (
                f"{s} W={W} {what}",
                [r["res"] for r in rows if r["sampler"] == s and r["W"] == W],
                [r[key] for r in rows if r["sampler"] == s and r["W"] == W],
            )
            for s in ("uniform", "occupancy")
            for W in (128, 256)
            for what, key in (("rays/s", "rays_per_s"), ("s/image", "render_s"))
        ],
        "image width (pixels)",
        "rays/s | seconds",
        log=True,
    )


def processes(args):
    """Train rays/s of 1 process with 2 threads against 2 processes with 1 thread each (torchrun,
    gloo), the same settings and the same global batch; and the bytes all-reduced per step."""

    settings = {
        **CONFIGS["cpu"],
        **RUN,
        "scene_dir": args.scene_dir,
        "res": args.res,
        "n_iters": args.iters,
        "i_test": 10**9,
        "device": "cpu",
        "out_dir": args.out,
    }
    launches = {
        "1 process x 2 threads": ([sys.executable], "2"),
        "2 processes x 1 thread": (
            [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"],
            "1",
        ),
    }
    result = {}
    for k, (label, (launcher, threads)) in enumerate(launches.items()):
        cmd = [*launcher, os.path.join(HERE, "nerf_single.py"), "train", *flags({**settings, "run_name": f"run{k}"})]
        print(f"== {label}: {' '.join(cmd)}", flush=True)
        subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": threads}, stdout=subprocess.DEVNULL)
        last = [json.loads(line) for line in open(os.path.join(args.out, f"run{k}", "metrics.jsonl"))][-1]
        result[label] = last["iter"] * settings["batch_rays"] / last["time"]
    sizes = {}
    for label, cfg in (("paper network (8x256, both)", ns.Config()), ("cpu preset", ns.Config(**ns.PRESETS["cpu"]))):
        sizes[label] = 4 * sum(p.numel() for p in ns.make_model(cfg).parameters())
    lines = [f"| {k} | {v:.0f} rays/s ({v / result['1 process x 2 threads']:.2f}x) |" for k, v in result.items()]
    lines += ["", "| network | gradients all-reduced per step |", "|---|---|"]
    lines += [f"| {k} | {v / 2**20:.2f} MiB |" for k, v in sizes.items()]
    with open(os.path.join(args.out, "processes.md"), "w") as f:
        f.write("\n".join(["| launch | train rays/s |", "|---|---|", *lines]) + "\n")
    with open(os.path.join(args.out, "processes.json"), "w") as f:
        json.dump({"rays_per_s": result, "allreduce_bytes": sizes, "settings": settings}, f, indent=1)
    print("\n".join(lines))


def gpu_check(args):
    """The whole program on a GPU, each step timed: both samplers' runs (run_configs: rays/s, test PSNR, s/image,
    a step's peak memory), a video and a mesh of the occupancy run, a 2-process run under torchrun (2 GPUs or
    more); gpu_check.json in --out."""
    import torch

    device = torch.device(args.device)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
    report = {"device": card, "torch": torch.__version__, "scene_dir": args.scene_dir, "res": args.res}
    report["budget_s"] = args.budget
    configs = {name: {**CONFIGS[name], **args.extra} for name in ("paper-uniform", "paper-occupancy")}
    report["configs"] = run_configs(configs, args)
    ckpt = os.path.join(args.out, "paper-occupancy", "latest.pt")
    t0 = time.perf_counter()
    ns.run_render(ckpt, n_frames=GPU_FRAMES)
    report["render_s_per_frame"] = (time.perf_counter() - t0) / GPU_FRAMES
    mesh = [sys.executable, os.path.join(HERE, "mesh.py"), "--checkpoint", ckpt, "--res", "256"]
    t0 = time.perf_counter()
    done = subprocess.run(mesh, capture_output=True, text=True)
    report["mesh"] = {"seconds": time.perf_counter() - t0, "exit": done.returncode, "said": done.stdout.strip()}
    if device.type == "cuda" and torch.cuda.device_count() >= 2:
        settings = {**run_settings("torchrun-2", configs["paper-occupancy"], args), "time_budget": args.budget / 2}
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
        subprocess.run([*cmd, os.path.join(HERE, "nerf_single.py"), "train", *flags(settings)], check=True)
        last = [json.loads(line) for line in open(os.path.join(args.out, "torchrun-2", "metrics.jsonl"))]
        train = [r for r in last if "loss" in r][-1]
        report["torchrun_2_rays_per_s"] = train["iter"] * settings.get("batch_rays", 4096) / train["time"]
    with open(os.path.join(args.out, "gpu_check.json"), "w") as f:
        json.dump(report, f, indent=1)
    for name, r in report["configs"].items():
        print(f"{name}: {r['rays_per_s']:.0f} rays/s, test {r['test_psnr']:.2f} dB, {r['render_s_per_image']:.2f} "
              f"s/image, step memory {r['peak_step_mem_mib_4096']:.0f} MiB")  # fmt: skip
    print(f"render {report['render_s_per_frame']:.2f} s/frame; mesh {report['mesh']['seconds']:.1f} s "
          f"(exit {report['mesh']['exit']}); {os.path.join(args.out, 'gpu_check.json')}")  # fmt: skip
    return report


GPU_FRAMES = 8  # --gpu_check: the video's frames


# ----------------------------------------------------------------------------- the viewer, in a headless browser
CHROMIUM = "/usr/bin/chromium"  # Debian's chromium package: Playwright drives the system's browser
# every image the page decodes is a frame shown
COUNT_FRAMES = """window.framesShown = 0; const made = URL.createObjectURL;
URL.createObjectURL = (blob) => { window.framesShown += blob.type === "image/jpeg"; return made(blob); };"""


@contextlib.contextmanager
def browser():
    """Headless Chromium, the system's, driven by Playwright (requirements-viewer.txt)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])  # as root, no sandbox
        try:
            yield chromium
        finally:
            chromium.close()


def open_page(chromium, url, width, height):
    """The viewer at url in a new tab of width x height, connected, a canvas pixel a screen pixel (viser lowers the
    ratio where WebGL is slow), without the notice that WebGL runs in software, which covers the view."""
    page = chromium.new_page(viewport={"width": width, "height": height})
    page.add_init_script(COUNT_FRAMES)
    page.goto(f"{url}/?fixedDpr=1")
    page.get_by_text("Connected").wait_for()
    notice = page.locator(".mantine-Notification-closeButton")
    if notice.count():
        notice.click()
        notice.wait_for(state="detached")
    return page


def frames_shown(page):
    return page.evaluate("window.framesShown")


def view_region(page):
    """The page's 3D view, screenshot (the control panel is docked beside it): uint8 [H, W, 3]."""
    return imageio.imread(page.screenshot(clip=page.locator("canvas").first.bounding_box()))[..., :3]


def drag(page, dx, seconds, moves_s=30):
    """Orbit the camera as a hand does: pressed at the view's centre and moved dx pixels across, a move every 1 /
    moves_s s (or as fast as the page takes them) for `seconds`; the seconds it took."""
    box = page.locator("canvas").first.bounding_box()
    x, y, n = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2, max(1, round(seconds * moves_s))
    page.mouse.move(x, y)
    page.mouse.down()
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        page.mouse.move(x + dx * k / n, y)
        time.sleep(max(0.0, t0 + k / moves_s - time.perf_counter()))
    page.mouse.up()
    return time.perf_counter() - t0


def viewer_bench(args):
    """The viewer's cost to training: a --preset cpu run with --view, past its grid's warm-up for --budget seconds in
    turns of TURN_S watched by a browser page (once it shows a frame; at rest, the view re-rendered as the run
    learns) and TURN_S with no page open, then stopped; steps/s (wall clock, between its log lines) in each. Then
    `view` of the run (or of --checkpoint, without training): the frames the page shows a second while the camera
    orbits for MOVE_S, and a screenshot at rest (viewer.png). The browser runs beside them, its WebGL in software:
    it draws the view without the training cameras, but for the screenshot."""
    report, ckpt = {"budget_s": args.budget, "turns": []}, args.checkpoint
    with browser() as chromium:
        if not ckpt:
            settings = {**ns.PRESETS["cpu"], "scene_dir": args.scene_dir, "res": args.res, "time_budget": 0,
                        "i_print": 10, "out_dir": args.out, "run_name": "watched", "device": args.device}  # fmt: skip
            cmd = [sys.executable, os.path.join(HERE, "nerf_single.py"), "train", *flags(settings), "--view"]
            proc, lines = watched([*cmd, "--port", "0"]), []
            reader = threading.Thread(target=lambda: lines.extend((time.perf_counter(), line) for line in proc.stdout))
            reader.start()
            warm = ns.Config().occ_warmup  # the grid's first measurement: steps before it are slower
            while proc.poll() is None and not any(
                " | loss " in line and int(line.split()[1]) > warm for _, line in lines
            ):
                time.sleep(1.0)
            url, end = next(line.split()[1] for _, line in lines if line.startswith("viewer: ")), time.perf_counter()
            while time.perf_counter() < end + args.budget:
                page = open_page(chromium, url, *PAGE)
                page.get_by_label("Training cameras").uncheck()
                shown = frames_shown(page)
                while frames_shown(page) == shown:
                    time.sleep(0.1)
                t0 = time.perf_counter()
                time.sleep(TURN_S)
                report["turns"].append({"watched": True, "from": t0, "to": time.perf_counter()})
                report["turns"][-1]["frames_s"] = (frames_shown(page) - shown) / TURN_S
                page.close()
                t0 = time.perf_counter()
                time.sleep(TURN_S)
                report["turns"].append({"watched": False, "from": t0, "to": time.perf_counter()})
            proc.terminate()  # SIGTERM: it stops after a step, with a checkpoint
            reader.join()
            if proc.wait() != 128 + signal.SIGTERM:
                raise subprocess.CalledProcessError(proc.returncode, cmd)
            for turn in report["turns"]:  # the steps/s between the log lines within it
                its = [
                    (t, int(line.split()[1]))
                    for t, line in lines
                    if " | loss " in line and turn["from"] <= t <= turn["to"]
                ]
                turn["steps_s"] = (its[-1][1] - its[0][1]) / (its[-1][0] - its[0][0]) if len(its) > 2 else None
            ckpt = os.path.join(args.out, "watched", "latest.pt")
        proc = watched(
            [sys.executable, os.path.join(HERE, "nerf_single.py"), "view", "--checkpoint", ckpt, "--port", "0"]
        )
        url = next(line.split()[1] for line in proc.stdout if line.startswith("viewer: "))
        page = open_page(chromium, url, *PAGE)
        page.get_by_label("Training cameras").uncheck()
        time.sleep(REST_S)
        shown = frames_shown(page)
        seconds = drag(page, PAGE[0] / 2, MOVE_S / 2) + drag(page, -PAGE[0] / 2, MOVE_S / 2)  # there and back
        report["moving_fps"], report["checkpoint"] = (frames_shown(page) - shown) / seconds, ckpt
        page.get_by_label("Training cameras").check()
        time.sleep(REST_S)
        shown = frames_shown(page)
        page.get_by_role("slider").press("End")  # the picture at the view's own size
        while frames_shown(page) == shown:
            time.sleep(0.1)
        time.sleep(1.0)
        page.screenshot(path=os.path.join(args.out, "viewer.png"))
        proc.terminate()
        proc.wait()
    if not args.checkpoint:
        rates = {w: [t["steps_s"] for t in report["turns"] if t["watched"] == w and t["steps_s"]] for w in (0, 1)}
        alone, seen = statistics.mean(rates[0]), statistics.mean(rates[1])
        report["cost"] = 1 - seen / alone
        print(f"steps/s alone {alone:.2f}, watched {seen:.2f} ({len(rates[1])} turns each way): the viewer costs "
              f"{report['cost']:.1%}")  # fmt: skip
    print(f"view: {report['moving_fps']:.1f} frames/s while the camera moves; {os.path.join(args.out, 'viewer.png')}")
    with open(os.path.join(args.out, "viewer.json"), "w") as f:
        json.dump(report, f, indent=1)
    return report


# --viewer: how long the camera orbits, and rests first; the browser's window; a turn watched, or not
MOVE_S, REST_S, PAGE, TURN_S = 10.0, 3.0, (800, 450), 30.0


def watched(cmd):  # a command whose lines are read as they come
    print("==", " ".join(cmd), flush=True)
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)


def report_row(name, r, base):
    """One configuration's row of bench.md, its ratios to the first configuration's."""
    o = {**ns.asdict(ns.Config()), **r["overrides"]}
    speed = f"{r['rays_per_s']:.0f} ({r['rays_per_s'] / base['rays_per_s']:.2f}x)"
    mem, base_mem = r["peak_step_mem_mib_4096"], base["peak_step_mem_mib_4096"]
    render, score = "-", "- | -"  # --no_test: not rendered, not scored
    if "test_psnr" in r:
        seconds, speedup = r["render_s_per_image"], base["render_s_per_image"] / r["render_s_per_image"]
        if "render_s_in_turn" in r:  # measured with the configurations in turn
            seconds, speedup = r["render_s_in_turn"], r["render_speedup_in_turn"]
        render = f"{seconds:.2f} ({speedup:.1f}x faster)"
        score = f"{r['test_psnr']:.2f} dB | {r['test_ssim']:.3f}"
    cells = [name, f"{o['N_coarse']}+{o['N_fine']}", r["iters"], speed, render]
    return "| " + " | ".join(map(str, [*cells, f"{mem:.0f} MiB ({mem / base_mem:.2f}x)", score])) + " |"


def write_report(results, args):
    with open(os.path.join(args.out, "bench.json"), "w") as f:
        json.dump(
            {"scene_dir": args.scene_dir, "res": args.res, "budget_s": args.budget, "configs": results}, f, indent=1
        )
    base = results[next(iter(results))]
    rows = [
        "| config | samples | iterations | train rays/s | render s/image | step memory @4096 rays | test PSNR | SSIM |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows += [report_row(name, r, base) for name, r in results.items()]
    lines = [
        f"{os.path.basename(os.path.normpath(args.scene_dir))} at {args.res}px, {args.budget:.0f} s of training "
        f"each{f' in turns of {args.turns:.0f} s' if args.turns else ''}, device {args.device}; ratios are to "
        f"{next(iter(results))}; the curve is {args.holdout} PSNR.",
        "",
        *rows,
        "",
    ]
    if "render_s_in_turn" in base:
        lines += [f"render s/image: the median over one test view in {TURN_VIEWS}, the configurations rendering in "
                  "turn view by view; the speed-up: the median of the views' ratios.", ""]  # fmt: skip
    for name, r in results.items():
        lines.append(
            f"- {name}: {args.holdout} PSNR by training seconds: "
            + ", ".join(f"({t:.0f} s, {p:.2f})" for t, p in r["curve"])
        )
        for m in r.get("marks", []):
            lines.append(
                f"- {name}: at {m['seconds']:.0f} s of training (iteration {m['iter']}), "
                f"test PSNR {m['test_psnr']:.2f} dB"
            )
    with open(os.path.join(args.out, "bench.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    plot(
        os.path.join(args.out, "psnr_vs_time.png"),
        f"{os.path.basename(os.path.normpath(args.scene_dir))} {args.res}px, {args.device}",
        [(name, *zip(*r["curve"])) for name, r in results.items()],
        "training seconds",
        f"{args.holdout} PSNR (dB)",
    )


def plot(path, title, series, xlabel, ylabel, log=False):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"matplotlib is not installed: {path} not drawn (pip install matplotlib)")
        return
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for label, x, y in series:
        ax.plot(x, y, marker="o", label=label)
    if log:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene_dir", default="data/nerf_synthetic/lego")
    p.add_argument("--res", type=int, help="image width (100; --gpu_check: 400)")
    p.add_argument(
        "--budget", type=float, help="seconds of training per configuration (600; --gpu_check: 150; --viewer: of turns)"
    )
    p.add_argument("--every", type=int, default=250, help="iterations between held-out scores during training")
    p.add_argument("--device", help="cpu unless given (--gpu_check: cuda)")
    p.add_argument("--out", default="bench")
    p.add_argument(
        "--configs",
        default=",".join(DEFAULT),
        help="comma-separated, from " + ",".join(CONFIGS) + "; NAME+FIELD=VALUE: that config with a change",
    )
    p.add_argument(
        "--holdout", choices=("val", "test"), help="the views scored during training (val; --gpu_check: test)"
    )
    p.add_argument("--no_test", action="store_true", help="leave out the final test scores (while choosing)")
    p.add_argument(
        "--marks", type=float, nargs="*", default=[], help="training seconds at which to score the test views"
    )
    p.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE",
        help="Config overrides on top of each config; the run's name says them",
    )
    p.add_argument(
        "--turns",
        type=float,
        default=0,
        help="seconds a configuration trains before the next one's turn (0: its whole budget at once)",
    )
    p.add_argument("--growth", action="store_true", help="cost against resolution and width instead")
    p.add_argument("--processes", action="store_true", help="1 process x 2 threads against 2 x 1 instead")
    p.add_argument("--gpu_check", action="store_true", help="the whole program on a GPU, lego at 400x400 (gpu_check)")
    p.add_argument("--iters", type=int, default=300, help="--processes: iterations of each run")
    p.add_argument("--viewer", action="store_true", help="the viewer's cost to training and frame rate instead")
    p.add_argument("--checkpoint", help="--viewer: the frame rate and picture of this run alone, no training")
    p.add_argument("--probe", help=argparse.SUPPRESS)
    p.add_argument("--probe_cost", nargs=4, help=argparse.SUPPRESS)
    args = p.parse_args()
    check = args.gpu_check  # its own defaults: lego at 400x400 on CUDA, a few minutes a sampler, reported on test
    args.budget = args.budget or (150.0 if check else 600.0)
    args.res = args.res or (400 if check else 100)
    args.device = args.device or ("cuda" if check else "cpu")
    args.holdout = args.holdout or ("test" if check else "val")
    if args.probe:
        print(probe_memory(args.probe))
        return
    if args.probe_cost:
        res, W, sampler, grid_from = args.probe_cost
        print(json.dumps(probe_cost(int(res), int(W), sampler, grid_from, args.scene_dir, args.device)))
        return
    os.makedirs(args.out, exist_ok=True)
    types = {f.name: f.type for f in ns.fields(ns.Config)}

    def settings(pairs, what):  # FIELD=VALUE texts as Config overrides
        try:
            return {
                k: ns.bool_value(v) if types[k] is bool else types[k](v) for k, v in (s.split("=", 1) for s in pairs)
            }
        except (KeyError, ValueError) as e:
            p.error(f"{what} takes FIELD=VALUE with a Config field: {e}")

    args.extra = settings(args.set, "--set")
    if args.growth:
        return growth(args)
    if args.processes:
        return processes(args)
    if args.gpu_check:
        return gpu_check(args)
    if args.viewer:
        return viewer_bench(args)
    names = args.configs.split(",")  # NAME, or NAME+FIELD=VALUE+...: a config with its own changes
    unknown = [n for n in names if n.split("+")[0] not in CONFIGS]
    if unknown:
        p.error(f"unknown configs {unknown}: choose from {list(CONFIGS)}")
    suffix = "".join(f"+{k}={v}" for k, v in args.extra.items())
    configs = {}
    for name in names:
        base, *changes = name.split("+")
        configs[name + suffix] = {**CONFIGS[base], **settings(changes, "--configs"), **args.extra}
    results = run_configs(configs, args)
    if not args.no_test and len(results) > 1:
        render_in_turn(results, args)
    write_report(results, args)


if __name__ == "__main__":
    main()
