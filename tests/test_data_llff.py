"""data/llff.py: the LLFF layout read as NeRF's load_llff_data reads it, checked on the built-in
forward-facing scene (whose cameras are known, and which is also written in the Blender layout),
on the real juicebox capture where it is there, and on every kind of bad input."""

import json
import math
import os
import re
import shutil
import tracemalloc

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from conftest import JUICEBOX, needs_juicebox
from data import DataError, llff
from data import scenes as scene_settings
from data.builtin import prepare

W, H, N, SEED = 32, 24, 24, 3  # non-square, so that fx and fy scale each by its own axis


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """The forward-facing built-in scene in both layouts: (llff dir, blender dir)."""
    root = tmp_path_factory.mktemp("forward")
    a = prepare.write_forward_scene(str(root / "llff"), W, height=H, n_views=N, seed=SEED, layout="llff")
    b = prepare.write_forward_scene(str(root / "blender"), W, height=H, n_views=N, seed=SEED, layout="blender")
    return a, b


def blender_frames(root):
    """{view name: (frame, meta)} of the Blender layout's three transforms files."""
    out = {}
    for split in ("train", "val", "test"):
        meta = json.load(open(os.path.join(root, f"transforms_{split}.json")))
        for fr in meta["frames"]:
            out[os.path.basename(fr["file_path"])] = (fr, meta, split)
    return out


def pinhole(c2w, fx, fy, cx, cy, width, height):
    """Rays through the pixel centres, x right, y up, looking down -z: origins, unit directions."""
    j, i = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    cam = np.stack([(i + 0.5 - cx) / fx, -(j + 0.5 - cy) / fy, -np.ones_like(i)], -1).reshape(-1, 3)
    d = cam @ np.asarray(c2w, dtype=np.float64)[:3, :3].T
    return np.broadcast_to(np.asarray(c2w, dtype=np.float64)[:3, 3], d.shape), d / np.linalg.norm(d, axis=-1)[:, None]


def is_rotation(R, tol=1e-6):
    R = np.asarray(R, dtype=np.float64)
    return np.abs(R.T @ R - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1) < tol


def area(img, k):
    """k x k block means of an [H, W, C] image, in float64."""
    h, w, c = img.shape
    return img.reshape(h // k, k, w // k, k, c).mean((1, 3))


def png(path):
    return imageio.imread(path).astype(np.float64) / 255


# -- the built-in forward-facing scene -------------------------------------------------------------------------


def test_cameras_are_the_makers_after_the_stated_normalisation(scenes):
    llff_dir, blender_dir = scenes
    cams = llff.cameras(llff_dir)
    c2w = prepare.forward_cameras(N, SEED).numpy()
    frames = blender_frames(blender_dir)
    names = [f"view_{k:03d}.png" for k in range(N)]
    assert cams["names"] == names
    depth = [np.load(os.path.join(blender_dir, frames[n[:-4]][0]["depth_file_path"])) for n in names]
    f = 0.5 * W / math.tan(0.5 * prepare.CAMERA_ANGLE_X)
    assert cams["hwf"] == pytest.approx((H, W, f), abs=1e-9)
    raw = np.array([[d.min(), d.max()] for d in depth], dtype=np.float64)
    assert np.all(raw[:, 0] > 0) and np.all(raw[:, 1] > raw[:, 0])

    # the rule, written out: scale by 1 / (0.75 * least near), then make the average pose the identity
    scale = 1.0 / (0.75 * raw[:, 0].min())
    P = c2w.copy()
    P[:, :3, 3] *= scale
    z = P[:, :3, 2].sum(0) / np.linalg.norm(P[:, :3, 2].sum(0))
    x = np.cross(P[:, :3, 1].sum(0), z)
    x /= np.linalg.norm(x)
    avg = np.eye(4)
    avg[:3, 0], avg[:3, 1], avg[:3, 2], avg[:3, 3] = x, np.cross(z, x), z, P[:, :3, 3].mean(0)
    expected = np.linalg.inv(avg) @ P

    assert cams["scale"] == pytest.approx(scale, rel=1e-6)
    np.testing.assert_allclose(cams["c2w_avg"], avg, atol=1e-6)
    np.testing.assert_allclose(cams["poses"], expected, atol=1e-6)
    np.testing.assert_allclose(cams["bounds"], raw * scale, rtol=1e-6)  # depths: the recentring keeps them
    assert cams["bounds"].min() == pytest.approx(1 / 0.75, rel=1e-12)
    np.testing.assert_allclose(cams["poses"][:, :3, 3].mean(0), 0, atol=1e-12)
    assert cams["poses"].dtype == np.float64 and cams["poses"].shape == (N, 4, 4)
    # normalise() on the same input is the same similarity, and leaves its input alone
    P0 = c2w.copy()
    poses, bounds, sc, c2w_avg = llff.normalise(P0, raw)
    np.testing.assert_array_equal(P0, c2w)
    np.testing.assert_allclose(poses, expected, atol=1e-6)
    np.testing.assert_allclose(c2w_avg, avg, atol=1e-6)


def test_pixel_rays_agree_with_the_same_scene_in_the_blender_layout(scenes):
    llff_dir, blender_dir = scenes
    cams = llff.cameras(llff_dir)
    frames = blender_frames(blender_dir)
    avg, scale = cams["c2w_avg"], cams["scale"]
    seen = 0
    for split in ("train", "val", "test"):
        s = llff.read(llff_dir, split, factor=1)
        assert s["rgba"][..., :3].shape[1:] == (H, W, 3) and s["rgba"][..., :3].dtype == np.float32
        for k, name in enumerate(s["names"]):
            fr, meta, bsplit = frames[name[:-4]]
            assert bsplit == split  # one split rule for both layouts
            fx, fy, cx, cy = s["intrinsics"][k]
            o, d = pinhole(s["poses"][k], fx, fy, cx, cy, W, H)
            o_world = (o @ avg[:3, :3].T + avg[:3, 3]) / scale  # back through the similarity
            d_world = d @ avg[:3, :3].T
            bo, bd = pinhole(
                fr["transform_matrix"], meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"], meta["w"], meta["h"]
            )
            np.testing.assert_allclose(o_world, bo, atol=1e-5)
            np.testing.assert_allclose(d_world, bd, atol=1e-6)
            img = png(os.path.join(blender_dir, fr["file_path"] + ".png"))
            np.testing.assert_allclose(s["rgba"][..., :3][k], img, atol=1e-6)
            seen += 1
    assert seen == N


def test_factor_reads_images_n_or_area_averages_the_nearest_larger(scenes, tmp_path):
    llff_dir, _ = scenes
    f = 0.5 * W / math.tan(0.5 * prepare.CAMERA_ANGLE_X)
    full = [png(os.path.join(llff_dir, "images", f"view_{k:03d}.png")) for k in range(0, N, 8)]
    half = [png(os.path.join(llff_dir, "images_2", f"view_{k:03d}.png")) for k in range(0, N, 8)]
    for a, b in zip(full, half):  # the maker's images_2: the 8-bit images' area average, rounded
        assert np.abs(area(a, 2) - b).max() <= 0.5 / 255 + 1e-9

    for factor in (0, 2):  # 0: the smallest images there are
        s = llff.read(llff_dir, "test", factor=factor)
        assert s["rgba"][..., :3].shape == (3, H // 2, W // 2, 3)
        np.testing.assert_allclose(s["rgba"][..., :3], np.stack(half), atol=1e-6)
        np.testing.assert_allclose(s["intrinsics"], np.tile([f / 2, f / 2, W / 4, H / 4], (3, 1)), rtol=1e-12)
    s = llff.read(llff_dir, "test", factor=4)  # no images_4: from images_2, not images/
    assert s["rgba"][..., :3].shape == (3, H // 4, W // 4, 3) and s["rgba"][..., :3].dtype == np.float32
    np.testing.assert_allclose(s["rgba"][..., :3], np.stack([area(b, 2) for b in half]), atol=1e-6)
    np.testing.assert_allclose(s["intrinsics"], np.tile([f / 4, f / 4, W / 8, H / 8], (3, 1)), rtol=1e-12)
    s = llff.read(llff_dir, "test", factor=1)
    np.testing.assert_allclose(s["intrinsics"][0], [f, f, W / 2, H / 2], rtol=1e-12)

    only = tmp_path / "only_images"  # no images_N at all: factor 0 is images/, factor 2 averaged from it
    os.makedirs(only)
    shutil.copy(os.path.join(llff_dir, "poses_bounds.npy"), only)
    shutil.copytree(os.path.join(llff_dir, "images"), only / "images")
    assert llff.read(str(only), "test", factor=0)["rgba"][..., :3].shape == (3, H, W, 3)
    s = llff.read(str(only), "test", factor=2)
    np.testing.assert_allclose(s["rgba"][..., :3], np.stack([area(a, 2) for a in full]), atol=1e-6)
    np.testing.assert_allclose(s["intrinsics"][0], [f / 2, f / 2, W / 4, H / 4], rtol=1e-12)
    # every skip-th view of the split, with its own pose and bounds
    t, t2 = llff.read(llff_dir, "train", factor=2), llff.read(llff_dir, "train", skip=2, factor=2)
    assert t2["names"] == t["names"][::2]
    np.testing.assert_array_equal(t2["poses"], t["poses"][::2])
    np.testing.assert_array_equal(t2["bounds"], t["bounds"][::2])
    assert t["poses"].dtype == np.float32 and t["bounds"].dtype == np.float32 and t["intrinsics"].dtype == np.float64


def test_splits_hold_out_every_8th_view_for_test_and_the_4th_after_for_val():
    for n in (2, 4, 5, 8, 9, 24, 64, 65):
        s = llff.splits(n)
        np.testing.assert_array_equal(s["test"], np.arange(0, n, 8))
        np.testing.assert_array_equal(s["val"], np.arange(4, n, 8))
        parts = [set(s[k].tolist()) for k in ("train", "val", "test")]
        assert sum(map(len, parts)) == n and set.union(*parts) == set(range(n))  # disjoint, covering
        assert len(s["train"]) > 0
        np.testing.assert_array_equal(s["train+val"], [k for k in range(n) if k % 8])  # all but the test views
    assert len(llff.splits(4)["val"]) == 0
    for n in (0, 1):
        with pytest.raises(DataError, match="cannot be split"):
            llff.splits(n)


def test_spiral_circles_the_average_pose_looking_at_the_focus(scenes):
    cams = llff.cameras(scenes[0])
    poses, bounds = cams["poses"], cams["bounds"]
    assert llff.spiral(poses, bounds).shape == (120, 4, 4)
    frames = llff.spiral(poses, bounds, n_frames=30, rots=2, zrate=0.5)
    assert frames.shape == (30, 4, 4) and frames.dtype == np.float32
    # after recentring the average pose is the identity: its axes are the world's
    radii = np.percentile(np.abs(poses[:, :3, 3]), 90, axis=0)
    focus = 1 / (0.25 / (0.9 * bounds.min()) + 0.75 / (5 * bounds.max()))
    target = np.array([0.0, 0.0, -focus])
    t = np.linspace(0, 4 * np.pi, 31)[:-1]
    np.testing.assert_allclose(
        frames[:, :3, 3], np.stack([np.cos(t), -np.sin(t), -np.sin(t / 2)], -1) * radii, atol=1e-5
    )
    for fr in frames.astype(np.float64):
        assert is_rotation(fr[:3, :3], 1e-5)
        np.testing.assert_array_equal(fr[3], [0, 0, 0, 1])
        c = fr[:3, 3]
        assert (c[0] / radii[0]) ** 2 + (c[1] / radii[1]) ** 2 <= 1 + 1e-5 and abs(c[2]) <= radii[2] + 1e-6
        look = (target - c) / np.linalg.norm(target - c)
        np.testing.assert_allclose(-fr[:3, 2], look, atol=1e-5)  # the focus point on the optical axis
        assert fr[:3, 1] @ poses[:, :3, 1].sum(0) > 0  # upright
    assert 1 / 0.75 < focus < 5 * bounds.max()


def test_prepare_writes_the_forward_scene_once_in_its_own_folder(tmp_path, capsys):
    root = prepare.prepare(8, str(tmp_path), kind="forward")
    assert root == os.path.join(str(tmp_path), "builtin", "forward-8")
    assert os.path.isfile(os.path.join(root, "poses_bounds.npy"))
    assert sorted(os.listdir(os.path.join(root, "images_2"))) == sorted(os.listdir(os.path.join(root, "images")))
    assert len(llff.cameras(root)["names"]) == 24
    assert os.listdir(os.path.join(str(tmp_path), "builtin")) == ["forward-8"]  # no temporary folder left
    assert "writing" in capsys.readouterr().out
    assert prepare.prepare(8, str(tmp_path), kind="forward") == root
    assert capsys.readouterr().out == ""  # there: not written again
    with pytest.raises(ValueError, match="kind"):
        prepare.prepare(8, str(tmp_path), kind="spherical")
    assert llff.main([root]) == 0 and "test: 3 views of 4x4" in capsys.readouterr().out


# -- the real capture ---------------------------------------------------------------------------------------


@needs_juicebox
def test_juicebox():
    raw = np.load(os.path.join(JUICEBOX, "poses_bounds.npy"))
    cams = llff.cameras(JUICEBOX)
    assert len(cams["names"]) == 64 and cams["names"][:3] == ["IMG_4831_0.jpg", "IMG_4831_1.jpg", "IMG_4831_10.jpg"]
    assert cams["hwf"][:2] == (1080, 1920) and cams["hwf"][2] == pytest.approx(1131.39, abs=1e-2)
    s = llff.read(JUICEBOX, "test", factor=4)
    assert s["rgba"][..., :3].shape == (8, 270, 480, 3) and s["names"] == [cams["names"][k] for k in range(0, 64, 8)]
    np.testing.assert_allclose(s["intrinsics"], np.tile([1131.39 / 4, 1131.39 / 4, 240, 135], (8, 1)), atol=1e-3)
    np.testing.assert_allclose(s["rgba"][..., :3][1], png(os.path.join(JUICEBOX, "images_4", s["names"][1])), atol=1e-6)
    assert cams["bounds"].min() == pytest.approx(1 / 0.75, rel=1e-12)
    assert cams["scale"] == pytest.approx(1 / (0.75 * raw[:, 15:].min()), rel=1e-12)
    np.testing.assert_allclose(cams["bounds"], raw[:, 15:] * cams["scale"], rtol=1e-12)
    np.testing.assert_allclose(cams["poses"][:, :3, 3].mean(0), 0, atol=1e-9)
    assert all(is_rotation(p[:3, :3], 1e-6) for p in cams["poses"])
    # back through the similarity, the poses are the file's, its columns turned to [right, up, back]
    m = raw[:, :15].reshape(-1, 3, 5)
    world = cams["c2w_avg"] @ cams["poses"]
    np.testing.assert_allclose(world[:, :3, :3], np.stack([m[:, :, 1], -m[:, :, 0], m[:, :, 2]], -1), atol=1e-9)
    np.testing.assert_allclose(world[:, :3, 3] / cams["scale"], m[:, :, 3], atol=1e-9)


# -- bad input ------------------------------------------------------------------------------------------------


def write_llff(root, n=3, h=4, w=6, f=5.0, seed=0):
    """A tiny valid LLFF scene of random images on the forward-facing scene's cameras: its rows."""
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "images"))
    rows = []
    for k, c2w in enumerate(prepare.forward_cameras(n, seed).numpy()):
        imageio.imwrite(os.path.join(root, "images", f"img_{k}.png"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        R = c2w[:3, :3]
        pose = np.concatenate([np.stack([-R[:, 1], R[:, 0], R[:, 2]], 1), c2w[:3, 3:], [[h], [w], [f]]], 1)
        rows.append(np.concatenate([pose.ravel(), [2.0 + 0.1 * k, 6.0]]))
    rows = np.stack(rows)
    np.save(os.path.join(root, "poses_bounds.npy"), rows)
    return rows


def rows_with(rows, fn):
    rows = rows.copy()
    m = rows[:, :15].reshape(-1, 3, 5)
    fn(m, rows)
    rows[:, :15] = m.reshape(-1, 15)
    return rows


BAD_ROWS = {  # what is wrong: how to make it so
    "wrong shape": lambda r: r[:, :15],
    "one dimension": lambda r: r.ravel(),
    "no rows": lambda r: r[:0],
    "strings": lambda r: r.astype(str),
    "NaN": lambda r: rows_with(r, lambda m, r: r.__setitem__((1, 3), np.nan)),
    "inf": lambda r: rows_with(r, lambda m, r: r.__setitem__((2, 16), np.inf)),
    "zero focal": lambda r: rows_with(r, lambda m, r: m.__setitem__((slice(None), 2, 4), 0.0)),
    "negative h": lambda r: rows_with(r, lambda m, r: m.__setitem__((slice(None), 0, 4), -4.0)),
    "zero w": lambda r: rows_with(r, lambda m, r: m.__setitem__((slice(None), 1, 4), 0.0)),
    "two cameras": lambda r: rows_with(r, lambda m, r: m.__setitem__((1, 2, 4), 7.0)),
    "zero near": lambda r: rows_with(r, lambda m, r: r.__setitem__((1, 15), 0.0)),
    "negative far": lambda r: rows_with(r, lambda m, r: r.__setitem__((1, 16), -1.0)),
    "far before near": lambda r: rows_with(r, lambda m, r: r.__setitem__((2, 16), 1.0)),
    "scaled rotation": lambda r: rows_with(
        r, lambda m, r: m.__setitem__((1, slice(None), slice(0, 3)), 1.01 * m[1, :, :3])
    ),
    "sheared rotation": lambda r: rows_with(r, lambda m, r: m.__setitem__((0, 0, 1), m[0, 0, 1] + 0.01)),
    "mirrored camera": lambda r: rows_with(r, lambda m, r: m.__setitem__((2, slice(None), 0), -m[2, :, 0])),
}


def test_cameras_with_parallel_axes_forced_into_a_box_are_an_error_naming_the_file(tmp_path):
    """A capture whose cameras all look one way has no point they look around: put in a box or contracted (its own
    choice is NDC), it is one DataError naming poses_bounds.npy, not numpy's LinAlgError or a centre far away."""
    rows = write_llff(str(tmp_path), n=4)
    same = rows_with(rows, lambda m, r: m.__setitem__((slice(None), slice(None), slice(0, 3)), m[0, :, :3]))
    np.save(tmp_path / "poses_bounds.npy", same)
    assert scene_settings.settings(str(tmp_path))["scene_space"] == "ndc"
    for space in ("box", "contract"):
        with pytest.raises(DataError, match=r"poses_bounds.npy: the 4 cameras' optical axes are parallel"):
            scene_settings.settings(str(tmp_path), space=space)


@pytest.mark.parametrize("what", list(BAD_ROWS))
def test_bad_poses_bounds_is_an_error_naming_the_file(tmp_path, what):
    rows = write_llff(str(tmp_path))
    llff.cameras(str(tmp_path))  # the scene as written is fine
    np.save(tmp_path / "poses_bounds.npy", BAD_ROWS[what](rows))
    with pytest.raises(DataError, match=re.escape(str(tmp_path / "poses_bounds.npy"))):
        llff.cameras(str(tmp_path))
    with pytest.raises(DataError, match=re.escape(str(tmp_path / "poses_bounds.npy"))):
        llff.read(str(tmp_path), "test")


def test_bad_scene_files_are_errors_naming_the_file(tmp_path):
    def fails(path, call=lambda: llff.read(str(scene), "test"), name=None):
        with pytest.raises(DataError, match=re.escape(str(name or path))) as e:
            call()
        return str(e.value)

    scene = tmp_path / "nowhere"
    fails(scene)  # no scene folder
    scene = tmp_path / "s"
    write_llff(str(scene))
    os.remove(scene / "poses_bounds.npy")
    fails(scene / "poses_bounds.npy")  # missing
    (scene / "poses_bounds.npy").write_bytes(b"\x93NUMPY garbage")
    fails(scene / "poses_bounds.npy")  # unreadable
    (scene / "poses_bounds.npy").write_bytes(b"")
    fails(scene / "poses_bounds.npy")  # empty

    def fresh(name, n=3):
        s = tmp_path / name
        write_llff(str(s), n=n)
        return s

    scene = fresh("fewer")
    os.remove(scene / "images" / "img_2.png")
    assert "holds 2 images" in fails(scene / "images", call=lambda: llff.cameras(str(scene)))
    scene = fresh("more")
    shutil.copy(scene / "images" / "img_0.png", scene / "images" / "img_3.jpg")
    assert "holds 4 images" in fails(scene / "images")
    scene = fresh("none")
    shutil.rmtree(scene / "images")
    fails(scene / "images", call=lambda: llff.cameras(str(scene)))
    scene = fresh("mixed")  # view 2 is not in the test split, still an error
    imageio.imwrite(scene / "images" / "img_2.png", np.zeros((4, 5, 3), dtype=np.uint8))
    assert "one size" in fails(scene / "images" / "img_2.png")
    scene = fresh("rotated")  # all one size, not the originals' shape
    for k in range(3):
        imageio.imwrite(scene / "images" / f"img_{k}.png", np.zeros((6, 4, 3), dtype=np.uint8))
    fails(scene / "images")
    scene = fresh("garbage")
    (scene / "images" / "img_0.png").write_bytes(b"not a png")
    fails(scene / "images" / "img_0.png")
    scene = fresh("truncated", n=2)
    imageio.imwrite(scene / "images" / "img_0.png", np.random.default_rng(1).integers(0, 256, (4, 6, 3), np.uint8))
    data = (scene / "images" / "img_0.png").read_bytes()
    (scene / "images" / "img_0.png").write_bytes(data[:45])  # the header, but not the pixels
    fails(scene / "images" / "img_0.png")
    scene = fresh("small")  # only smaller images than asked for
    os.rename(scene / "images", scene / "images_2")
    assert "never upsampled" in fails(scene / "images", call=lambda: llff.read(str(scene), "test", factor=1))
    scene = fresh("three")
    assert "empty" in fails(scene / "poses_bounds.npy", call=lambda: llff.read(str(scene), "val"))
    scene = fresh("one", n=1)
    assert "cannot be split" in fails(scene / "poses_bounds.npy", call=lambda: llff.read(str(scene), "train"))


def test_main_says_what_is_wrong_with_exit_code_2(tmp_path, capsys):
    write_llff(str(tmp_path), n=5)
    assert llff.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "5 views" in out and "train: 3 views of 6x4" in out and "val: 1 views" in out
    os.remove(tmp_path / "images" / "img_4.png")
    assert llff.main([str(tmp_path)]) == 2
    assert str(tmp_path / "images") in capsys.readouterr().err


def test_rgba_images_keep_their_alpha_composited_as_a_blender_scenes(tmp_path):
    """A capture with its background removed: the alpha of its images is the views' alphas, and
    their colour is composited on the background before it is averaged down."""
    write_llff(tmp_path, n=10, h=4, w=6)
    rng = np.random.default_rng(1)
    imgs = [rng.integers(0, 256, (4, 6, 4), dtype=np.uint8) for _ in range(10)]
    for k, img in enumerate(imgs):
        imageio.imwrite(tmp_path / "images" / f"img_{k}.png", img)
    x = np.stack([imgs[k] for k in llff.splits(10)["train"]]).astype(np.float32) / 255
    on_white = x[..., :3] * x[..., 3:] + 1 - x[..., 3:]
    v = scene_settings.load(str(tmp_path), "train", 0, background=1.0, space="ndc")
    np.testing.assert_allclose(v.alphas.numpy(), x[..., 3], atol=1e-6)
    np.testing.assert_allclose(v.images.numpy(), on_white, atol=1e-6)
    half = scene_settings.load(str(tmp_path), "train", 3, background=1.0, space="ndc")
    np.testing.assert_allclose(half.images.numpy(), on_white.reshape(7, 2, 2, 3, 2, 3).mean((2, 4)), atol=1e-6)
    np.testing.assert_allclose(half.alphas.numpy(), x[..., 3].reshape(7, 2, 2, 3, 2).mean((2, 4)), atol=1e-6)


def test_full_size_images_are_downsampled_one_at_a_time(tmp_path):
    """images/ alone, read at a small width: each image is averaged down as it is read, the split
    never held at full size (75 of a phone's 4032x3024 photographs would take 15 GB as floats)."""
    write_llff(tmp_path, n=16, h=300, w=400)
    tracemalloc.start()
    try:
        v = scene_settings.load(str(tmp_path), "train", 20, space="ndc")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    frame = 300 * 400 * 4 * 4  # one image as float32 RGBA; the 12 training views at full size are 12 of these
    assert peak < 3 * frame, peak
    names = sorted(os.listdir(tmp_path / "images"))  # img_0, img_1, img_10, ...: the rows' order
    want = np.stack([png(tmp_path / "images" / names[k]) for k in llff.splits(16)["train"]])
    np.testing.assert_allclose(v.images.numpy(), want.reshape(12, 15, 20, 20, 20, 3).mean((2, 4)), atol=1e-6)
    torch.testing.assert_close(v.camera.focal, torch.full((12, 2), 5.0 / 20))
