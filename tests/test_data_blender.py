"""The Blender-format reader: compositing, area downsampling, intrinsics, every image kind it can
read, and every bad scene one `error:` line naming the file, with nothing the user had changed."""

import json
import math
import os
import shutil
import struct
import zlib

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import cli_flags, load_blender, snapshot, tiny_config, user_error, write_scene


def test_loader_composites_on_white_and_keeps_size(tmp_path):
    imgs = write_scene(tmp_path, n=2, H=8, W=8, camera_angle_x=0.9)
    v = load_blender(str(tmp_path), "train", 8, white_bkgd=True)
    rgba = np.stack(imgs["train"]).astype(np.float32) / 255
    want = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
    np.testing.assert_allclose(v.images.numpy(), want, atol=1e-6)
    np.testing.assert_allclose(v.alphas.numpy(), rgba[..., 3], atol=1e-6)
    assert v.camera.focal == pytest.approx((0.5 * 8 / math.tan(0.45),) * 2)
    assert v.camera.center == (4.0, 4.0)
    black = load_blender(str(tmp_path), "train", 8, white_bkgd=False)
    np.testing.assert_allclose(black.images.numpy(), rgba[..., :3] * rgba[..., 3:], atol=1e-6)


def test_loader_area_downsamples_and_scales_focal(tmp_path):
    imgs = write_scene(tmp_path, n=2, H=8, W=8, camera_angle_x=0.9)
    v = load_blender(str(tmp_path), "train", 4)
    rgba = np.stack(imgs["train"]).astype(np.float32) / 255
    comp = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
    want = comp.reshape(2, 4, 2, 4, 2, 3).mean((2, 4))  # 2x2 box average
    np.testing.assert_allclose(v.images.numpy(), want, atol=1e-5)
    full = load_blender(str(tmp_path), "train", 8)
    assert v.camera.focal[0] == pytest.approx(full.camera.focal[0] / 2)
    assert (v.camera.height, v.camera.width) == (4, 4)
    with pytest.raises(ns.UserError, match="larger"):
        load_blender(str(tmp_path), "train", 16)


def test_loader_testskip(tmp_path):
    write_scene(tmp_path, n=6)
    v = load_blender(str(tmp_path), "test", 8, skip=4)
    full = load_blender(str(tmp_path), "test", 8)
    assert len(v.poses) == 2
    assert torch.equal(v.poses[1], full.poses[4])


def test_loader_missing_scene_says_how_to_get_it(tmp_path):
    with pytest.raises(ns.UserError, match="data/README.md"):
        load_blender(str(tmp_path / "nope"), "train", 8)


def write_png(path, a):
    """A PNG of any bit depth and channel count, by hand: 16-bit colour cannot be written
    through imageio."""
    H, W = a.shape[:2]
    a = a.reshape(H, W, -1)
    color_type = {1: 0, 2: 4, 3: 2, 4: 6}[a.shape[2]]
    raw = b"".join(b"\0" + a[j].astype(f">u{a.dtype.itemsize}").tobytes() for j in range(H))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    ihdr = struct.pack(">IIBBBBB", W, H, 8 * a.dtype.itemsize, color_type, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def test_grey_rgb_and_16_bit_images_are_read_correctly(tmp_path):
    imgs = write_scene(tmp_path, n=5, splits=("train",))
    rng = np.random.default_rng(3)
    rgba16 = rng.integers(0, 65536, size=(8, 8, 4)).astype(np.uint16)
    grey16 = rng.integers(0, 65536, size=(8, 8)).astype(np.uint16)
    write_png(tmp_path / "train" / "r_0.png", rgba16)  # 16-bit RGBA
    write_png(tmp_path / "train" / "r_1.png", grey16)  # 16-bit grey
    write_png(tmp_path / "train" / "r_2.png", imgs["train"][2][..., :3])  # RGB, no alpha
    write_png(tmp_path / "train" / "r_3.png", imgs["train"][3][..., [0, 3]])  # grey + alpha
    v = load_blender(str(tmp_path), "train", 8, white_bkgd=True)
    x = rgba16 / 65535.0
    np.testing.assert_allclose(
        v.images[0].numpy(), x[..., :3] * x[..., 3:] + 1 - x[..., 3:], atol=2.01 / 255
    )  # 8 bits of rgb and of alpha
    np.testing.assert_allclose(v.alphas[0].numpy(), x[..., 3], atol=1.01 / 255)
    np.testing.assert_allclose(v.images[1].numpy(), np.repeat(grey16[..., None] / 65535.0, 3, -1), atol=1e-6)
    np.testing.assert_allclose(v.images[2].numpy(), imgs["train"][2][..., :3] / 255.0, atol=1e-6)
    assert torch.all(v.alphas[1:3] == 1)
    la = imgs["train"][3][..., [0, 3]] / 255.0
    np.testing.assert_allclose(
        v.images[3].numpy(), np.repeat(la[..., :1] * la[..., 1:] + 1 - la[..., 1:], 3, -1), atol=1e-6
    )
    np.testing.assert_allclose(v.alphas[3].numpy(), la[..., 1], atol=1e-6)


def test_instant_ngp_intrinsics_are_used(tmp_path):
    write_scene(tmp_path, n=2, H=6, W=8, splits=("train",))
    p = tmp_path / "transforms_train.json"
    meta = json.load(open(p))
    del meta["camera_angle_x"]
    meta.update(fl_x=7.0, fl_y=9.0, cx=3.25, cy=2.5, w=8, h=6)
    json.dump(meta, open(p, "w"))
    v = load_blender(str(tmp_path), "train", 8)
    assert v.camera == ns.Camera(6, 8, (7.0, 9.0), (3.25, 2.5))
    half = load_blender(str(tmp_path), "train", 4)
    assert half.camera.focal == (3.5, 4.5) and half.camera.center == (3.25 / 2, 1.25)
    meta.pop("fl_y")  # one focal length: square pixels
    json.dump(meta, open(p, "w"))
    assert load_blender(str(tmp_path), "train", 8).camera.focal == (7.0, 7.0)
    write_scene(tmp_path / "blender", n=1, H=6, W=8, camera_angle_x=0.9, splits=("train",))
    v = load_blender(str(tmp_path / "blender"), "train", 8)
    assert v.camera.focal == pytest.approx((4 / math.tan(0.45),) * 2) and v.camera.center == (4.0, 3.0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A scene and a run trained on it: what a user has and must not lose."""
    root = tmp_path_factory.mktemp("user")
    write_scene(root / "scene", n=3)  # eval reads views 0 and 2 (testskip 2): break view 2
    cfg = tiny_config(root / "scene", root / "ckpts", n_iters=2, i_save=2)
    ns.train(cfg)
    return root, cfg


def edit_json(scene, fn):
    for split in ("train", "test"):
        p = os.path.join(scene, f"transforms_{split}.json")
        meta = json.load(open(p))
        fn(meta)
        json.dump(meta, open(p, "w"))


def edit_pose(scene, fn):
    """fn changes frame 2's transform_matrix (a list of rows) in both splits."""
    edit_json(scene, lambda m: fn(m["frames"][2]["transform_matrix"]))


def write_text(path, text):
    with open(path, "w") as f:
        f.write(text)


def truncate(path):
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: len(data) // 2])


def float_tiff(scene):
    from PIL import Image

    for split in ("train", "test"):
        Image.fromarray(np.random.rand(8, 8).astype(np.float32)).save(os.path.join(scene, split, "r_2.tif"))
    edit_json(scene, lambda m: m["frames"][2].update(file_path=m["frames"][2]["file_path"] + ".tif"))


def escape(meta):
    meta["frames"][2]["file_path"] = "../../x"


BAD_SCENES = {  # name: (how to break a copy of the scene, words the message must hold)
    "missing": (lambda s: shutil.rmtree(s), ["not found", "--scene_dir builtin"]),
    "empty": (lambda s: [shutil.rmtree(s), os.makedirs(s)], ["empty", "transforms_"]),
    "not json": (
        lambda s: [write_text(os.path.join(s, f"transforms_{x}.json"), "{frames: oops") for x in ("train", "test")],
        ["transforms_", "not valid JSON"],
    ),
    "no frames": (lambda s: edit_json(s, lambda m: m.pop("frames")), ["transforms_", "frames"]),
    "no focal": (lambda s: edit_json(s, lambda m: m.pop("camera_angle_x")), ["transforms_", "camera_angle_x"]),
    "bad pose": (
        lambda s: edit_json(s, lambda m: m["frames"][2].update(transform_matrix=[[1, 0], [0, 1]])),
        ["transforms_", "frame 2", "4x4"],
    ),
    "image missing": (
        lambda s: [os.remove(os.path.join(s, x, "r_2.png")) for x in ("train", "test")],
        ["r_2.png", "not found"],
    ),
    "image truncated": (
        lambda s: [truncate(os.path.join(s, x, "r_2.png")) for x in ("train", "test")],
        ["r_2.png", "truncated"],
    ),
    "not an image": (
        lambda s: [write_text(os.path.join(s, x, "r_2.png"), "hello") for x in ("train", "test")],
        ["r_2.png", "cannot be read"],
    ),
    "sizes differ": (
        lambda s: [
            imageio.imwrite(os.path.join(s, x, "r_2.png"), np.zeros((6, 8, 4), np.uint8)) for x in ("train", "test")
        ],
        ["r_2.png", "8x6", "one size"],
    ),
    "float pixels": (float_tiff, ["r_2.tif", "float32"]),
    "escapes": (lambda s: edit_json(s, escape), ["../../x", "outside the scene directory"]),
    "intrinsics disagree": (lambda s: edit_json(s, lambda m: m.update(w=16, h=8)), ["transforms_", "16x8", "8x8"]),
    # cameras
    "pose not finite": (lambda s: edit_pose(s, lambda P: P[0].__setitem__(3, float("nan"))), ["frame 2", "NaN or inf"]),
    "pose scaled": (
        lambda s: edit_pose(s, lambda P: [row.__setitem__(c, 1.1 * row[c]) for row in P[:3] for c in range(3)]),
        ["frame 2", "not orthonormal"],
    ),
    "pose mirrored": (
        lambda s: edit_pose(s, lambda P: [row.__setitem__(0, -row[0]) for row in P[:3]]),
        ["frame 2", "determinant -1", "mirrored"],
    ),
    "pose bottom row": (lambda s: edit_pose(s, lambda P: P.__setitem__(3, [0, 0, 1, 1])), ["frame 2", "bottom row"]),
    "angle zero": (
        lambda s: edit_json(s, lambda m: m.update(camera_angle_x=0)),
        ["transforms_", "camera_angle_x", "(0, pi)"],
    ),
    "angle in degrees": (
        lambda s: edit_json(s, lambda m: m.update(camera_angle_x=39.6)),
        ["camera_angle_x", "in degrees?"],
    ),
    "principal point NaN": (
        lambda s: edit_json(s, lambda m: m.update(cx=float("nan"))),
        ["transforms_", "principal point"],
    ),
    "focal negative": (
        lambda s: edit_json(s, lambda m: m.update(fl_x=-5.0)),
        ["transforms_", "focal length must be positive"],
    ),
}


@pytest.mark.parametrize("case", list(BAD_SCENES))
@pytest.mark.parametrize("cmd", ["train", "eval"])
def test_bad_scene_is_a_user_error_and_changes_nothing(trained, tmp_path, capsys, case, cmd):
    user, cfg = trained
    scene = tmp_path / "scene"
    shutil.copytree(user / "scene", scene)
    breaks, words = BAD_SCENES[case]
    breaks(str(scene))
    before, scene_before = snapshot(user), snapshot(tmp_path)
    if cmd == "train":  # into the user's existing run: a half-started run would overwrite it
        argv = ["train", "--scene_dir", str(scene), *cli_flags(cfg, scene_dir=None)]
    else:
        argv = ["eval", "--checkpoint", str(user / "ckpts" / "run" / "latest.pt"), "--scene_dir", str(scene)]
    user_error(capsys, argv, words)
    assert snapshot(user) == before and snapshot(tmp_path) == scene_before
