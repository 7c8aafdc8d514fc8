"""The built-in scene: exact ground truth, rays that agree with it (non-square, off-centre cameras
too), written once and atomically."""

import json
import math
import os

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import load_blender
from data import blender
from data.builtin import prepare as builtin


def scene_sdf(x):
    """Signed distance to the built-in shapes, written from their parameters alone."""
    d = []
    for c, r, _ in builtin.SPHERES:
        d.append((x - torch.tensor(c, dtype=x.dtype)).norm(dim=-1) - r)
    for lo, hi, _ in builtin.BOXES:
        lo, hi = torch.tensor(lo, dtype=x.dtype), torch.tensor(hi, dtype=x.dtype)
        q = (x - (lo + hi) / 2).abs() - (hi - lo) / 2
        d.append(q.clamp(min=0).norm(dim=-1) + q.max(-1).values.clamp(max=0))
    return torch.stack(d).min(0).values


def first_hit(rays_o, rays_d, near=2.0, far=6.0, n=2000):
    """March each ray densely: the first t inside a shape (inf if none), step (far-near)/n."""
    t = torch.linspace(near, far, n, dtype=torch.float64)
    inside = scene_sdf(rays_o.double()[:, None] + rays_d.double()[:, None] * t[:, None]) <= 0
    first = torch.where(inside.any(-1), t[inside.float().argmax(-1)], torch.full_like(rays_o[:, 0].double(), np.inf))
    return first


def test_builtin_scene_is_deterministic_and_exact(tmp_path):
    splits = {"train": 3, "test": 2}
    a = builtin.write_scene(str(tmp_path / "a"), 24, splits=splits, seed=1)
    b = builtin.write_scene(str(tmp_path / "b"), 24, splits=splits, seed=1)
    c = builtin.write_scene(str(tmp_path / "c"), 24, splits=splits, seed=2)
    for name in ("train/r_0.png", "train/r_2_depth.npy", "test/r_1.png", "transforms_train.json"):
        assert open(os.path.join(a, name), "rb").read() == open(os.path.join(b, name), "rb").read(), name
    meta, other = (json.load(open(os.path.join(s, "transforms_train.json"))) for s in (a, c))
    assert meta["camera_angle_x"] == 0.6911 and len(meta["frames"]) == 3
    assert meta["frames"][0]["transform_matrix"] != other["frames"][0]["transform_matrix"]
    v = load_blender(a, "train", 24)
    assert set(np.unique(v.alphas.numpy())) == {0.0, 1.0}  # one ray per pixel centre
    assert torch.all((v.depths == 0) == (v.alphas == 0))
    hit = v.depths[v.alphas > 0]
    assert hit.min() > 2.0 and hit.max() < 6.0  # inside the default near / far
    cams = v.poses[:, :3, 3]
    torch.testing.assert_close(cams.norm(dim=-1), torch.full((3,), 4.0))
    assert torch.all(cams[:, 2] > 0)  # upper hemisphere


def test_rays_of_a_non_square_off_centre_scene_hit_the_shapes_at_the_gt_depth(tmp_path):
    W, H, cx, cy = 40, 26, 23.0, 10.5
    root = builtin.write_scene(str(tmp_path / "s"), W, height=H, center=(cx, cy), splits={"train": 2})
    v = load_blender(root, "train", W)
    assert (v.camera.height, v.camera.width) == (H, W) and v.camera.center[0].tolist() == [cx, cy]
    meta = json.load(open(os.path.join(root, "transforms_train.json")))
    assert v.camera.focal[0].tolist() == pytest.approx([meta["fl_x"], meta["fl_y"]])
    for k in range(2):
        rays_o, rays_d = ns.get_rays(H, W, v.camera.focal[k], v.poses[k], v.camera.center[k])
        t = first_hit(rays_o.reshape(-1, 3), rays_d.reshape(-1, 3)).reshape(H, W)
        opaque = v.alphas[k] > 0.5
        assert opaque.float().mean() > 0.2
        assert torch.all(torch.isinf(t[~opaque]))  # background rays miss every shape
        found = opaque & torch.isfinite(t)
        err = (t[found] - v.depths[k][found].double()).abs()
        assert err.max() < 2 * 4.0 / 2000  # the march's step: z-depth, not distance
        # a ray the march misses only grazes a shape: at its exact depth it is within a step of the surface
        grazing = opaque & ~found
        assert grazing.sum() <= 0.01 * opaque.sum()
        at = rays_o[grazing].double() + rays_d[grazing].double() * v.depths[k][grazing].double()[:, None]
        assert (scene_sdf(at).abs() < 1e-4).all()
    # downsampled 2x: each pixel's ray is the mean of its four, its depth their alpha-weighted mean
    half = load_blender(root, "train", W // 2)
    assert half.camera.center[0].tolist() == [cx / 2, cy / 2]
    _, d_half = ns.get_rays(H // 2, W // 2, half.camera.focal[0], half.poses[0], half.camera.center[0])
    _, d_full = ns.get_rays(H, W, v.camera.focal[0], v.poses[0], v.camera.center[0])
    torch.testing.assert_close(d_half, d_full.reshape(H // 2, 2, W // 2, 2, 3).mean((1, 3)))
    a4 = v.alphas[0].reshape(H // 2, 2, W // 2, 2)
    d4 = v.depths[0].reshape(H // 2, 2, W // 2, 2)
    cover = a4.sum((1, 3))
    assert ((cover > 0) & (cover < 4)).any()  # edge pixels, partly covered
    want = torch.where(cover > 0, (d4 * a4).sum((1, 3)) / cover.clamp(min=1), torch.zeros_like(cover))
    torch.testing.assert_close(half.depths[0], want)
    torch.testing.assert_close(half.alphas[0], cover / 4)


def test_the_fisheye_walk_is_seen_through_its_lens_and_its_twin_through_a_pinhole(tmp_path):
    """The walk-around capture through its 150-degree fisheye, read as the program reads it: each pixel's ray
    (data/lens.py) is the closed form's, at the angle from the axis of the pixel's radius in focal lengths (75
    degrees at the corners), and cast into the scene it sees the colour written there, as the pinhole twin's
    rays of the same focal length do through a pinhole; the fisheye's images seen through a pinhole do not."""
    for fisheye in (True, False):
        root = builtin.write_around_capture(str(tmp_path / str(fisheye)), 32, n_views=6, fisheye=fisheye)
        h, w, intrinsics, dist, _ = blender.load(root, "train", 0, 1.0)[3]
        (fx, fy, cx, cy), lens = intrinsics[0].tolist(), None if dist is None else dist[0]
        assert (h, w, fx, fy, cx, cy) == (24, 32, 20 / math.radians(75), 20 / math.radians(75), 16, 12)
        assert (lens is not None) == fisheye and (not fisheye or lens.tolist() == [0.0] * 4)
        _, d = ns.get_rays(h, w, (fx, fy), torch.eye(4), (cx, cy), lens)  # camera space: the axis is -z
        j, i = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        r_d = torch.hypot((i - cx) / fx, (j - cy) / fy).double()
        angle = torch.atan2(d[..., :2].norm(dim=-1), -d[..., 2]).double()
        assert (angle - (r_d if fisheye else torch.atan(r_d))).abs().max() < 1e-6
        if fisheye:
            assert r_d.max() == pytest.approx(math.radians(75) * math.hypot(31, 23) / math.hypot(32, 24))
        meta = json.load(open(os.path.join(root, "transforms.json")))
        for frame in meta["frames"]:
            c2w = torch.tensor(frame["transform_matrix"], dtype=torch.float64)
            image = imageio.imread(os.path.join(root, frame["file_path"] + ".png")) / 255
            seen = {}
            for name, through in (("lens", lens), ("pinhole", None)):
                rays = ns.get_rays(h, w, (fx, fy), c2w.float(), (cx, cy), through)
                rgb = builtin.cast_around(*(r.reshape(-1, 3).double() for r in rays))[1].reshape(h, w, 3).numpy()
                seen[name] = (np.abs(rgb - image) <= 1 / 255).all(-1).mean()
            assert seen["lens"] > 0.98 and (not fisheye or seen["pinhole"] < 0.5), seen  # fp32 rays: a few edges move


def test_builtin_is_written_once_and_atomically(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    prepare = builtin
    real = prepare.write_scene

    def crash(root, W):
        real(root, W, splits={"train": 1})
        raise KeyboardInterrupt

    monkeypatch.setattr(prepare, "write_scene", crash)
    with pytest.raises(KeyboardInterrupt):
        load_blender("builtin", "train", 16)
    assert os.listdir(tmp_path / "data" / "builtin") == []  # no scene that looks complete
    monkeypatch.setattr(prepare, "write_scene", real)
    v = load_blender("builtin", "train", 16)
    assert len(v.poses) == prepare.SPLITS["train"] and v.depths is not None
    stamp = os.path.getmtime(tmp_path / "data" / "builtin" / "16" / "train" / "r_0.png")
    load_blender("builtin", "test", 16)
    assert os.path.getmtime(tmp_path / "data" / "builtin" / "16" / "train" / "r_0.png") == stamp
    assert os.listdir(tmp_path / "data" / "builtin") == ["16"]
