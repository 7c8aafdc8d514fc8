"""Speed against error: train several configurations side by side, each for the same
wall-clock budget on the same scene and resolution, then measure and compare them.

    python bench.py --scene_dir data/nerf_synthetic/lego --res 100 --budget 600 --out bench

Each configuration trains in its own process (`nerf_single.py train`), and a second
process measures the peak memory of one training step at the paper's 4096-ray batch from
its final checkpoint. Writes bench.json, bench.md and psnr_vs_time.png (the plot needs
matplotlib, an optional dependency of this script alone) into --out.
"""
import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))

# the same network for every configuration; the sampler, the precision and the number of
# samples change. The occupancy sampler puts its samples only into occupied space, a small
# part of the segment [near, far] the uniform sampler spreads its samples over, so 12+24
# samples still lie denser there than 32+64 do; the same-samples run shows what skipping
# empty space alone gives.
COMMON = dict(W=128, N_coarse=32, N_fine=64, batch_rays=1024, warmup_iters=100, precrop_iters=100,
              i_test=250, i_print=50, i_save=10 ** 9, i_video=10 ** 9, testskip=8, n_iters=10 ** 7)
CONFIGS = {
    "uniform-fp32": dict(sampler="uniform", precision="fp32"),
    "uniform-bf16": dict(sampler="uniform", precision="bf16"),
    "occupancy-bf16": dict(sampler="occupancy", precision="bf16", N_coarse=12, N_fine=24),
    "occupancy-bf16-32+64": dict(sampler="occupancy", precision="bf16"),
}
BASELINE = "uniform-fp32"


def probe_memory(ckpt_path, batch_rays=4096, steps=2):
    """Peak memory (MiB) that training steps add on top of the loaded model and data."""
    import torch
    sys.path.insert(0, HERE)
    import nerf_single as ns
    state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    cfg = ns.Config(**state["config"])
    cfg.batch_rays = batch_rays
    device = ns.pick_device(cfg.device)
    dtype = ns.pick_precision(cfg.precision, device)
    views = ns.load_blender(cfg.scene_dir, "train", cfg.res, cfg.white_bkgd)
    views.images, views.poses = views.images.to(device, torch.float16), views.poses.to(device)
    model = ns.make_model(cfg).to(device)
    model.load_state_dict(state["model"])
    grid = ns.grid_from_checkpoint(state, cfg, device, ckpt_path)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, eps=1e-7)
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)
    it = state["iter"]
    ns.train_step(model, opt, scaler, views, cfg, it, device, dtype, grid)   # allocate Adam's state
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:   # Linux: writing 5 to clear_refs resets the peak resident set size (VmHWM)
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        base = vm("VmRSS")
    for k in range(steps):
        ns.train_step(model, opt, scaler, views, cfg, it + 1 + k, device, dtype, grid)
    peak = torch.cuda.max_memory_allocated() if device.type == "cuda" else vm("VmHWM")
    return (peak - base) / 2 ** 20


def vm(field):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"{field} not in /proc/self/status")


def run_config(name, overrides, args):
    run = os.path.join(args.out, name)
    os.makedirs(run, exist_ok=True)
    settings = {**COMMON, **overrides, "scene_dir": args.scene_dir, "res": args.res,
                "time_budget": args.budget, "out_dir": args.out, "run_name": name, "device": args.device}
    cmd = [sys.executable, os.path.join(HERE, "nerf_single.py"), "train"]
    for k, v in settings.items():
        cmd += [f"--{k}", str(v)]
    print(f"== {name}: {' '.join(cmd[2:])}", flush=True)
    with open(os.path.join(run, "train.log"), "w") as log:
        subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True)
    ckpt = os.path.join(run, "latest.pt")
    mem = subprocess.run([sys.executable, __file__, "--probe", ckpt], capture_output=True, text=True, check=True)
    records = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
    train = [r for r in records if "loss" in r]
    tests = [r for r in records if "test_psnr" in r]
    last = train[-1]
    result = {
        "overrides": {**COMMON, **overrides}, "device": args.device, "precision": overrides["precision"],
        "iters": last["iter"], "train_seconds": last["time"],
        "rays_per_s": last["iter"] * COMMON["batch_rays"] / last["time"],
        "render_s_per_image": tests[-1]["seconds_per_image"],
        "peak_step_mem_mib_4096": float(mem.stdout.strip().splitlines()[-1]),
        "curve": [[r["time"], r["test_psnr"]] for r in tests],
        "curve_iters": [[r["iter"], r["test_psnr"]] for r in tests],
        "test_psnr": tests[-1]["test_psnr"], "test_ssim": tests[-1]["test_ssim"],
    }
    print(f"   {result['iters']} iterations, {result['rays_per_s']:.0f} rays/s, test PSNR "
          f"{result['test_psnr']:.2f} dB, {result['render_s_per_image']:.2f} s/image, "
          f"step memory {result['peak_step_mem_mib_4096']:.0f} MiB", flush=True)
    return result


def equal_iteration(results, a, b):
    """Test PSNR of a and b at the largest iteration both evaluated."""
    ca, cb = dict(map(tuple, results[a]["curve_iters"])), dict(map(tuple, results[b]["curve_iters"]))
    common = sorted(set(ca) & set(cb))
    return (common[-1], ca[common[-1]], cb[common[-1]]) if common else None


def write_report(results, args):
    with open(os.path.join(args.out, "bench.json"), "w") as f:
        json.dump({"scene_dir": args.scene_dir, "res": args.res, "budget_s": args.budget, "configs": results}, f, indent=1)
    base = results[BASELINE]
    rows = ["| config | samples | iterations | train rays/s | render s/image | step memory @4096 rays | test PSNR | SSIM |",
            "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        samples = f"{r['overrides']['N_coarse']}+{r['overrides']['N_fine']}"
        rows.append(f"| {name} | {samples} | {r['iters']} | {r['rays_per_s']:.0f} ({r['rays_per_s'] / base['rays_per_s']:.2f}x) | "
                    f"{r['render_s_per_image']:.2f} ({base['render_s_per_image'] / r['render_s_per_image']:.1f}x faster) | "
                    f"{r['peak_step_mem_mib_4096']:.0f} MiB ({r['peak_step_mem_mib_4096'] / base['peak_step_mem_mib_4096']:.2f}x) | "
                    f"{r['test_psnr']:.2f} dB | {r['test_ssim']:.3f} |")
    lines = [f"Lego at {args.res}px, {args.budget:.0f} s of training each, device {args.device}; "
             f"ratios are to {BASELINE}.", "", *rows, ""]
    for a, b in (("occupancy-bf16", "uniform-bf16"), ("occupancy-bf16-32+64", "uniform-bf16")):
        if a in results and b in results:
            eq = equal_iteration(results, a, b)
            sa, sb = results[a]["rays_per_s"] / results[b]["rays_per_s"], \
                results[b]["render_s_per_image"] / results[a]["render_s_per_image"]
            lines.append(f"{a} against {b} (same precision): {sa:.2f}x the training rays/s, renders {sb:.1f}x faster"
                         + (f"; at iteration {eq[0]} test PSNR {eq[1]:.2f} vs {eq[2]:.2f} dB ({eq[1] - eq[2]:+.2f} dB)."
                            if eq else "."))
    with open(os.path.join(args.out, "bench.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: psnr_vs_time.png not drawn (pip install matplotlib)")
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, r in results.items():
        t, p = zip(*r["curve"])
        ax.plot(t, p, marker="o", label=name)
    ax.set_xlabel("training seconds")
    ax.set_ylabel("test PSNR (dB)")
    ax.set_title(f"lego {args.res}px, {args.device}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "psnr_vs_time.png"), dpi=120)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene_dir", default="data/nerf_synthetic/lego")
    p.add_argument("--res", type=int, default=100)
    p.add_argument("--budget", type=float, default=600.0, help="seconds of training per configuration")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="bench")
    p.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated subset of " + ",".join(CONFIGS))
    p.add_argument("--probe", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.probe:
        print(probe_memory(args.probe))
        return
    names = args.configs.split(",")
    unknown = [n for n in names if n not in CONFIGS]
    if unknown:
        p.error(f"unknown configs {unknown}: choose from {list(CONFIGS)}")
    if BASELINE not in names:
        p.error(f"the baseline {BASELINE} must be among the configs: ratios are to it")
    results = {name: run_config(name, CONFIGS[name], args) for name in names}
    write_report(results, args)


if __name__ == "__main__":
    main()
