"""What the tests share: where the real scenes are, tiny scenes and configs, the command line run
in-process or as a subprocess, and the precisions the numerics are checked in."""

import hashlib
import json
import os
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import nerf_single as ns
from data import scenes
from data.blender import pose_spherical
from data.builtin import prepare as builtin

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # pyproject.toml puts it on sys.path

if os.environ.get("PYTEST_XDIST_WORKER"):  # a worker a core (-n auto): one thread each, in the runs they start too
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"

# The files whose runs take longest, longest first: with a file a worker (--dist loadfile --no-loadscope-reorder,
# which keeps this order) the workers end together; xdist's own order, by how many tests a file has, can leave one
# of them for last.
LONGEST = ("test_mesh", "test_runs", "test_scenes", "test_distributed", "test_devices", "test_train_lego")


def pytest_collection_modifyitems(items):
    place = {name: k for k, name in enumerate(LONGEST)}
    items.sort(key=lambda item: place.get(item.path.stem, len(LONGEST)))  # stable: each file's tests in their order


def scene_dir(variable, *where):
    """A real scene: in $variable if set, else the first of `where` (relative to the project) that exists."""
    if os.environ.get(variable):
        return os.environ[variable]
    paths = [os.path.normpath(os.path.join(ROOT, *w.split("/"))) for w in where]
    return next((p for p in paths if os.path.isdir(p)), paths[-1])


# The real lego scene (400x400): NERF_LEGO_DIR, or where data/nerf_synthetic/prepare.py puts it, or
# ../shared/data beside the project. Tests that need it are skipped, saying so, where it is absent.
LEGO = scene_dir("NERF_LEGO_DIR", "data/nerf_synthetic/lego", "../shared/data/nerf_synthetic/lego")
needs_lego = pytest.mark.skipif(
    not os.path.isfile(os.path.join(LEGO, "transforms_train.json")),
    reason=f"lego scene not found at {LEGO} (set NERF_LEGO_DIR)",
)
# A real phone capture in the LLFF layout: NERF_JUICEBOX_DIR, or ../shared/data/real/juicebox.
JUICEBOX = scene_dir("NERF_JUICEBOX_DIR", "../shared/data/real/juicebox")
needs_juicebox = pytest.mark.skipif(
    not os.path.isfile(os.path.join(JUICEBOX, "poses_bounds.npy")),
    reason=f"juicebox capture not found at {JUICEBOX} (set NERF_JUICEBOX_DIR)",
)


def cpu_fp16_autocast():
    with torch.autocast("cpu", dtype=torch.float16):
        return torch.nn.functional.linear(torch.ones(1, 2), torch.ones(2, 2)).dtype == torch.float16


# the precisions the numerics are held in: fp32, bf16 and fp16 autocast on the CPU (where this PyTorch
# has it), fp16 autocast on CUDA (where a GPU is present)
PRECISIONS = [pytest.param(("cpu", None), id="fp32"), pytest.param(("cpu", torch.bfloat16), id="cpu-bf16")]
if cpu_fp16_autocast():
    PRECISIONS.append(pytest.param(("cpu", torch.float16), id="cpu-fp16"))
if torch.cuda.is_available():
    PRECISIONS.append(pytest.param(("cuda", torch.float16), id="cuda-fp16"))


def distort(x, y, k):
    """Where lens k puts the point (x, y) of the plane z = 1 (float64 arrays), from its equations, written apart
    from data/lens.py: k = (k1, k2, p1, p2, k3) OpenCV's radial-tangential lens, r^2 = x^2 + y^2; k = (k1, k2, k3,
    k4) the equidistant fisheye (OpenCV's fisheye module, COLMAP's *_FISHEYE): the angle theta = atan r from the
    axis put at the radius theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(k) == 4:
        r = np.hypot(x, y)
        theta = np.arctan(r)
        theta_d = theta * (1 + k[0] * theta**2 + k[1] * theta**4 + k[2] * theta**6 + k[3] * theta**8)
        s = np.divide(theta_d, r, out=np.ones_like(r), where=r > 0)
        return x * s, y * s
    k1, k2, p1, p2, k3 = k
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    return x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y


def write_scene(root, n=4, H=8, W=8, camera_angle_x=0.8, seed=0, splits=("train", "val", "test")):
    """A tiny Blender-format scene of random RGBA images on cameras of radius 4 around the
    origin. Returns {split: [uint8 RGBA arrays]} for checking what the loader made of them."""
    rng = np.random.default_rng(seed)
    out = {}
    for split in splits:
        os.makedirs(os.path.join(root, split), exist_ok=True)
        frames, imgs = [], []
        for k in range(n):
            img = rng.integers(0, 256, size=(H, W, 4), dtype=np.uint8)
            imageio.imwrite(os.path.join(root, split, f"r_{k}.png"), img)
            c2w = pose_spherical(360.0 * k / n, -30.0, 4.0).tolist()
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": c2w})
            imgs.append(img)
        with open(os.path.join(root, f"transforms_{split}.json"), "w") as f:
            json.dump({"camera_angle_x": camera_angle_x, "frames": frames}, f)
        out[split] = imgs
    return out


def scene_config(**kw):
    """A Config as scenes.resolve leaves it for a Blender scene: t in [2, 6], the box +-1.5."""
    return ns.Config(**{"near": 2.0, "far": 6.0, "bound": 1.5, "scene_space": "box", "testskip": 8, **kw})


def load_blender(scene_dir, split, res, white_bkgd=True, skip=1):
    """A split of a Blender scene at width res, as the program loads it."""
    return scenes.load_views(ns.Config(scene_dir=str(scene_dir), res=res, white_bkgd=white_bkgd), split, skip)


def tiny_config(scene_dir, out_dir, **kw):
    """A network and sampler small enough to train in seconds on a CPU: the paper's uniform
    sampler on the paper's background, which these tests pin down (tests/test_occupancy.py has its own)."""
    base = dict(
        scene_dir=str(scene_dir),
        out_dir=str(out_dir),
        run_name="run",
        res=8,
        W=16,
        D=2,
        skip=0,
        L_pos=4,
        L_dir=2,
        N_coarse=8,
        N_fine=8,
        batch_rays=64,
        n_iters=10,
        warmup_iters=2,
        precrop_iters=0,
        testskip=2,
        i_print=5,
        i_test=1000,
        i_video=1000,
        i_save=5,
        precision="fp32",
        device="cpu",
        chunk=256,
        sampler="uniform",
        random_bkgd=False,
    )
    base.update(kw)
    return ns.Config(**base)


def step_config(scene_dir, out_dir, sampler, **kw):
    """The tiny run of the distributed tests: both samplers, fp32, a batch that halves."""
    return tiny_config(
        scene_dir, out_dir, sampler=sampler, batch_rays=256, occ_res=16, occ_warmup=2, occ_every=2, res=16, **kw
    )


def cli_flags(cfg, **changes):
    """The command-line flags that make cfg (with changes); a change of None leaves the field out."""
    settings = {**vars(cfg), **changes}
    return [a for k, v in settings.items() if v is not None for a in (f"--{k}", str(v))]


def run_cli(*args, cwd=None):
    """nerf_single.py in a subprocess: what a terminal sees."""
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, "nerf_single.py"), *args], capture_output=True, text=True, cwd=cwd
    )


def user_error(capsys, argv, words=()):
    """main(argv) in-process is one `error:` line on stderr holding `words`, with exit code 2."""
    rc = ns.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: "), err
    for w in words:
        assert w in err[0], err[0]
    return err[0]


def snapshot(root):
    """Every file under root and a hash of its bytes: what a failed command must leave unchanged."""
    files = (os.path.join(d, f) for d, _, names in os.walk(root) for f in names)
    return {os.path.relpath(p, root): hashlib.sha256(open(p, "rb").read()).hexdigest() for p in files}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A scene and a run trained on it: what a user has and must not lose."""
    root = tmp_path_factory.mktemp("user")
    write_scene(root / "scene", n=3)  # eval reads views 0 and 2 (testskip 2): break view 2
    cfg = tiny_config(root / "scene", root / "ckpts", n_iters=2, i_save=2)
    ns.train(cfg)
    return root, cfg


def fixed_grid(cfg):
    """An occupancy mask of the cells within radius 1 of the origin: the same in every process."""
    grid = ns.OccupancyGrid(cfg.bound, cfg.occ_res, "cpu")
    centres = (torch_cells(cfg.occ_res) + 0.5) * (2 * cfg.bound / cfg.occ_res) - cfg.bound
    return grid.lookup(centres) & (centres.norm(dim=-1) < 1.0)


def torch_cells(n):
    i = torch.arange(n**3)
    return torch.stack([i // n**2, i // n % n, i % n], -1).float()


def deterministic_samples():
    """Make training's stratified and inverse-CDF samples the evenly spaced ones, so that a
    step's result depends on its rays alone (not on which process drew which random numbers)."""
    stratified, sample_pdf = ns.stratified, ns.sample_pdf
    ns.stratified = lambda near, far, R, N, perturb, device, n=None: stratified(near, far, R, N, False, device, n)
    ns.sample_pdf = lambda bins, weights, N, det=False, u=None: sample_pdf(bins, weights, N, det=True)


def occ_config(root, out, **kw):
    base = dict(
        res=8, sampler="occupancy", occ_res=16, occ_warmup=4, occ_every=2, batch_rays=128, lr=5e-3, n_iters=8, i_save=1
    )
    base.update(kw)
    return tiny_config(root, out, **base)


@pytest.fixture(scope="module")
def builtin_root(tmp_path_factory):
    return builtin.write_scene(str(tmp_path_factory.mktemp("builtin")), 8, splits={"train": 6, "val": 2, "test": 2})
