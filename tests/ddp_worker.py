"""Run by tests/test_distributed.py under torchrun (2 CPU processes, gloo):

    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/ddp_worker.py MODE OUT SCENE

MODE all, in one launch (each launch starts three interpreters that import torch: seconds apiece):
  step:     one real train_step per sampler, each process given its half of a fixed batch (the size
            train_step asks for is recorded); saves gradients, parameters, grid to OUT/<sampler>_rank<r>.pt
  empty:    as step with the occupancy sampler, but the second process's rays all miss the scene box (no
            occupied sample); saves to OUT/empty_rank<r>.pt
  grid:     several real grid updates; saves each process's grid to OUT/grid_rank<r>.pt
  failures: the whole program once for each failure of FAILURES below, raised in the second process
            alone; saves each run's exit code and seconds to OUT/failures_rank<r>.json
MODE lost: the whole program, the second process running out of memory in a backward pass, where the
           first waits in the gradients' all-reduce: no agreement can reach it
"""

import gc
import json
import os
import sys
import time

import torch
import torch.distributed as dist

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import nerf_single as ns  # noqa: E402
from conftest import cli_flags, deterministic_samples, fixed_grid, step_config  # noqa: E402


def on_second_process_from_call(name, at, change):
    """ns.<name> with its result (or its call) changed by `change` on the second process from its
    at-th call on; returns a function that puts the original back."""
    original, calls = getattr(ns, name), []

    def wrapped(*a, **k):
        calls.append(1)
        if dist.get_rank() == 1 and len(calls) >= at:
            return change(original, *a, **k)
        return original(*a, **k)

    setattr(ns, name, wrapped)
    return lambda: setattr(ns, name, original)


def out_of_memory(original, *a, **k):
    raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")


def broken(original, *a, **k):
    raise RuntimeError("broken on purpose")


def nan_targets(original, *a, **k):
    rays_o, rays_d, target, alpha = original(*a, **k)
    return rays_o, rays_d, target * float("nan"), alpha


def nan_density(original, nets, *a, **k):
    with torch.no_grad():  # this process's copy of the weights (inside its DDP wrapper)
        nets["coarse"].module.sigma_layer.bias.fill_(float("nan"))
    return original(nets, *a, **k)


FAILURES = {  # name: (function, call from which it fails, how, Config changes)
    "step-oom": ("render_batch", 3, out_of_memory, dict(i_save=100)),
    "eval-broken": ("render_image", 1, broken, dict(n_iters=4, testskip=1)),  # a val view for each
    "nan-density": ("render_batch", 3, nan_density, {}),
    "nan-loss": ("sample_batch", 3, nan_targets, {}),
}


def failures(out, scene):
    rank, results = dist.get_rank(), {}
    for name, (function, at, change, settings) in FAILURES.items():
        put_back = on_second_process_from_call(function, at, change)
        cfg = step_config(scene, out, "uniform", **{"n_iters": 10, "i_save": 2, "run_name": name, **settings})
        t0 = time.time()
        results[name] = {"rc": ns.main(["train", *cli_flags(cfg)]), "seconds": time.time() - t0}
        put_back()
    with open(f"{out}/failures_rank{rank}.json", "w") as f:
        json.dump(results, f)


def lost(out, scene):
    def backward_out_of_memory(original, run, i):
        hook = run.model["fine"].rgb_layer.weight.register_hook(lambda g: out_of_memory(None))
        try:
            return original(run, i)
        finally:
            hook.remove()

    on_second_process_from_call("train_step", 3, backward_out_of_memory)
    cfg = step_config(scene, out, "uniform", n_iters=10, i_save=2, run_name="lost")
    sys.exit(ns.main(["train", *cli_flags(cfg)]))


def work(out, scene):
    """The step, empty and grid modes. Their runs (and their DDP wrappers, which hold the process
    group) are freed when it returns: left for the interpreter's exit, gloo's threads can abort it."""
    rank, world, sample = dist.get_rank(), dist.get_world_size(), ns.sample_batch
    samplers = ns.stratified, ns.sample_pdf
    deterministic_samples()  # until the failures, which run the program as it is
    for mode, sampler in (("step", "uniform"), ("step", "occupancy"), ("empty", "occupancy"), ("grid", "occupancy")):
        cfg = step_config(scene, out, sampler)
        run = ns.Run(cfg)
        cfg = run.cfg  # with what the scene decided
        if mode == "grid":
            for it in range(cfg.occ_warmup, cfg.occ_warmup + 5 * cfg.occ_every, cfg.occ_every):
                ns.train_step(run, it)  # each process's rays see their own cells ...
                run.grid.seen[rank::world] *= 0.5  # ... and, so that the records surely differ, half of each fades
                ns.update_grid(run.grid, run.model["fine"].density, it, cfg)
            torch.save(run.grid.state_dict(), f"{out}/grid_rank{rank}.pt")
            continue
        if run.grid is not None:
            run.grid.occupied = fixed_grid(cfg)
        torch.manual_seed(123)  # the same batch on every process ...
        rays_o, rays_d, target, alpha = sample(run.train_views, cfg.batch_rays, run.device)
        if mode == "empty" and rank == 1:  # ... but here every ray points away from the box
            rays_o, rays_d = torch.full_like(rays_o, 5.0), torch.ones_like(rays_d)
        half = slice(rank * cfg.batch_rays // world, (rank + 1) * cfg.batch_rays // world)
        batch, asked = (rays_o[half], rays_d[half], target[half], alpha[half]), []
        ns.sample_batch = lambda views, n, *a, batch=batch, asked=asked: asked.append(n) or batch
        loss, _, _ = ns.train_step(run, 0)
        ns.sample_batch = sample
        torch.save(
            {
                "grads": {k: p.grad for k, p in run.model.named_parameters()},
                "params": run.model.state_dict(),
                "loss": loss.item(),
                "asked": asked,
            },
            f"{out}/{sampler if mode == 'step' else mode}_rank{rank}.pt",
        )
    ns.stratified, ns.sample_pdf = samplers


mode, out, scene = sys.argv[1:4]
if mode == "lost":  # the whole program: it joins the process group itself
    lost(out, scene)
dist.init_process_group("gloo")
work(out, scene)
gc.collect()  # the steps' runs go before the whole program runs in this process group
failures(out, scene)
gc.collect()  # runs held in reference cycles go now, with the process group alive: at exit gloo's threads abort
dist.destroy_process_group()
