"""Run by tests/test_distributed.py under torchrun (2 CPU processes, gloo):

    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/ddp_worker.py MODE OUT SCENE

step:      one real train_step per sampler, each process given its half of a fixed batch;
           saves its gradients, parameters and grid to OUT/<sampler>_rank<r>.pt
grid:      several real grid updates; saves each process's grid to OUT/grid_rank<r>.pt
empty:     the second process's rays all miss the scene box (no occupied sample): the step
           must still complete on both; saves gradients as in step
nonfinite: the whole program, with the second process's targets NaN from its 3rd batch on
"""

import os
import sys

import torch
import torch.distributed as dist

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import nerf_single as ns  # noqa: E402
from conftest import cli_flags, deterministic_samples, fixed_grid, step_config  # noqa: E402

mode, out, scene = sys.argv[1:4]
if mode == "nonfinite":
    sample, calls = ns.sample_batch, []

    def poisoned(*a, **k):
        rays_o, rays_d, target = sample(*a, **k)
        calls.append(1)
        return rays_o, rays_d, target * float("nan") if len(calls) >= 3 and dist.get_rank() == 1 else target

    ns.sample_batch = poisoned
    cfg = step_config(scene, out, "uniform", n_iters=10, i_save=2)
    sys.exit(ns.main(["train", *cli_flags(cfg)]))


def work(mode, out, scene):
    """The step, grid or empty mode. Its runs (and their DDP wrappers, which hold the process
    group) are freed when it returns: left for the interpreter's exit, gloo's threads can abort it."""
    rank, world, sample = dist.get_rank(), dist.get_world_size(), ns.sample_batch
    deterministic_samples()
    for sampler in ("uniform", "occupancy") if mode == "step" else ("occupancy",):
        cfg = step_config(scene, out, sampler)
        run = ns.Run(cfg)
        if mode == "grid":
            for it in range(cfg.occ_warmup, cfg.occ_warmup + 5 * cfg.occ_every, cfg.occ_every):
                ns.update_grid(run.grid, run.model["fine"].density, it, cfg)
            torch.save({"density": run.grid.density, "occupied": run.grid.occupied}, f"{out}/grid_rank{rank}.pt")
            continue
        if run.grid is not None:
            run.grid.occupied = fixed_grid(cfg)
        torch.manual_seed(123)  # the same batch on every process ...
        rays_o, rays_d, target = sample(run.train_views, cfg.batch_rays, run.device)
        if mode == "empty" and rank == 1:  # ... but here every ray points away from the box
            rays_o, rays_d = torch.full_like(rays_o, 5.0), torch.ones_like(rays_d)
        half = slice(rank * cfg.batch_rays // world, (rank + 1) * cfg.batch_rays // world)
        batch = rays_o[half], rays_d[half], target[half]
        ns.sample_batch = lambda *a, batch=batch, **k: batch
        loss, _, _ = ns.train_step(run, 0)
        torch.save(
            {
                "grads": {k: p.grad for k, p in run.model.named_parameters()},
                "params": run.model.state_dict(),
                "loss": loss.item(),
            },
            f"{out}/{sampler}_rank{rank}.pt",
        )


dist.init_process_group("gloo")
work(mode, out, scene)
dist.destroy_process_group()
