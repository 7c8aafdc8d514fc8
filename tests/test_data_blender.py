"""The Blender-format reader: compositing, area downsampling, intrinsics, every image kind it can
read, and every bad scene one `error:` line naming the file, with nothing the user had changed;
and captures in one transforms.json (nerfstudio, instant-ngp): split, normalised, their cameras."""

import json
import math
import os
import re
import shutil
import struct
import tracemalloc
import zlib

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from conftest import cli_flags, load_blender, snapshot, user_error, write_scene
from data import DataError, blender, llff, scenes


def test_loader_composites_on_white_and_keeps_size(tmp_path):
    imgs = write_scene(tmp_path, n=2, H=8, W=8, camera_angle_x=0.9)
    v = load_blender(str(tmp_path), "train", 8, white_bkgd=True)
    rgba = np.stack(imgs["train"]).astype(np.float32) / 255
    want = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
    np.testing.assert_allclose(v.images.numpy(), want, atol=1e-6)
    np.testing.assert_allclose(v.alphas.numpy(), rgba[..., 3], atol=1e-6)
    torch.testing.assert_close(v.camera.focal, torch.full((2, 2), 0.5 * 8 / math.tan(0.45)))  # one pair a view
    assert v.camera.center.tolist() == [[4.0, 4.0]] * 2 and v.camera.dist is None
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
    torch.testing.assert_close(v.camera.focal, full.camera.focal / 2)
    assert (v.camera.height, v.camera.width) == (4, 4)
    with pytest.raises(DataError, match="larger"):
        load_blender(str(tmp_path), "train", 16)


def test_loader_testskip(tmp_path):
    write_scene(tmp_path, n=6)
    v = load_blender(str(tmp_path), "test", 8, skip=4)
    full = load_blender(str(tmp_path), "test", 8)
    assert len(v.poses) == 2
    assert torch.equal(v.poses[1], full.poses[4])


def test_loader_missing_scene_says_how_to_get_it(tmp_path):
    with pytest.raises(DataError, match="data/README.md"):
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
    np.testing.assert_allclose(v.images[0].numpy(), x[..., :3] * x[..., 3:] + 1 - x[..., 3:], atol=1e-6)  # 16 bits
    np.testing.assert_allclose(v.alphas[0].numpy(), x[..., 3], atol=1e-6)
    np.testing.assert_allclose(v.images[1].numpy(), np.repeat(grey16[..., None] / 65535.0, 3, -1), atol=1e-6)
    np.testing.assert_allclose(v.images[2].numpy(), imgs["train"][2][..., :3] / 255.0, atol=1e-6)
    assert torch.all(v.alphas[1:3] == 1)
    la = imgs["train"][3][..., [0, 3]] / 255.0
    np.testing.assert_allclose(
        v.images[3].numpy(), np.repeat(la[..., :1] * la[..., 1:] + 1 - la[..., 1:], 3, -1), atol=1e-6
    )
    np.testing.assert_allclose(v.alphas[3].numpy(), la[..., 1], atol=1e-6)


def test_palette_png_with_transparency_keeps_its_alpha(tmp_path):
    from PIL import Image

    write_scene(tmp_path, n=1, splits=("train",))
    rng = np.random.default_rng(4)
    index = rng.integers(0, 4, (8, 8), dtype=np.uint8)
    palette = rng.integers(0, 256, (4, 3), dtype=np.uint8)
    pal = Image.fromarray(index, "P")
    pal.putpalette(palette.ravel().tolist())
    pal.save(tmp_path / "train" / "r_0.png", transparency=2)  # palette entry 2 is transparent
    v = load_blender(str(tmp_path), "train", 8, white_bkgd=False)
    alpha = (index != 2).astype(np.float32)
    np.testing.assert_allclose(v.alphas[0].numpy(), alpha, atol=1e-6)
    np.testing.assert_allclose(v.images[0].numpy(), palette[index] / 255.0 * alpha[..., None], atol=1e-6)


def test_cmyk_jpeg_is_ink_on_white_and_opaque(tmp_path):
    from PIL import Image

    write_scene(tmp_path, n=2, splits=("train",))
    for k, ink in ((0, (0, 0, 0, 0)), (1, (0, 255, 255, 0))):  # white paper; magenta and yellow ink: red
        os.remove(tmp_path / "train" / f"r_{k}.png")
        Image.new("CMYK", (8, 8), ink).save(tmp_path / "train" / f"r_{k}.jpg", quality=100)
    v = load_blender(str(tmp_path), "train", 8, white_bkgd=False)
    assert torch.all(v.alphas == 1)
    np.testing.assert_allclose(v.images[0].numpy(), np.ones((8, 8, 3)), atol=1.01 / 255)
    np.testing.assert_allclose(v.images[1].numpy(), np.broadcast_to([1.0, 0.0, 0.0], (8, 8, 3)), atol=1.01 / 255)


def test_16_bit_rgb_png_keeps_its_16_bits(tmp_path):
    write_scene(tmp_path, n=1, splits=("train",))
    rgb16 = np.random.default_rng(4).integers(0, 65536, size=(8, 8, 3)).astype(np.uint16)
    write_png(tmp_path / "train" / "r_0.png", rgb16)
    v = load_blender(str(tmp_path), "train", 8, white_bkgd=False)
    np.testing.assert_allclose(v.images[0].numpy(), rgb16 / 65535.0, atol=1e-6)  # not Pillow's 8 bits


def test_instant_ngp_intrinsics_are_used(tmp_path):
    write_scene(tmp_path, n=2, H=6, W=8, splits=("train",))
    p = tmp_path / "transforms_train.json"
    meta = json.load(open(p))
    del meta["camera_angle_x"]
    meta.update(fl_x=7.0, fl_y=9.0, cx=3.25, cy=2.5, w=8, h=6)
    json.dump(meta, open(p, "w"))
    v = load_blender(str(tmp_path), "train", 8)
    assert (v.camera.height, v.camera.width, v.camera.focal.tolist(), v.camera.center.tolist()) == (
        6, 8, [[7.0, 9.0]] * 2, [[3.25, 2.5]] * 2)  # fmt: skip
    half = load_blender(str(tmp_path), "train", 4)
    assert half.camera.focal[0].tolist() == [3.5, 4.5] and half.camera.center[0].tolist() == [3.25 / 2, 1.25]
    meta.pop("fl_y")  # one focal length: square pixels
    json.dump(meta, open(p, "w"))
    assert load_blender(str(tmp_path), "train", 8).camera.focal[0].tolist() == [7.0, 7.0]
    write_scene(tmp_path / "blender", n=1, H=6, W=8, camera_angle_x=0.9, splits=("train",))
    v = load_blender(str(tmp_path / "blender"), "train", 8)
    assert v.camera.focal[0].tolist() == pytest.approx([4 / math.tan(0.45)] * 2)
    assert v.camera.center[0].tolist() == [4.0, 3.0]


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
        ["r_2.png", "8x6", "r_0.png", "8x8", "one aspect ratio per split"],
    ),
    "float pixels": (float_tiff, ["r_2.tif", "float32"]),
    "missing outside the scene": (
        lambda s: edit_json(s, lambda m: m["frames"][2].update(file_path="../../x")),
        ["../../x.png not found", "frame 2"],
    ),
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


# ----------------------------------------------------------------------------- captures: one transforms.json
CENTRE = np.array([0.3, -0.2, 0.5])  # what every camera of a test capture looks at


def capture_c2w(k):
    """OpenGL camera-to-world of a capture's camera k: around CENTRE at 3..5, looking at it."""
    rng = np.random.default_rng(k)
    azimuth, z = 2 * math.pi * k / 10 + rng.uniform(-0.2, 0.2), rng.uniform(0.1, 0.8)
    eye = CENTRE + rng.uniform(3, 5) * np.array(
        [math.sqrt(1 - z * z) * math.cos(azimuth), math.sqrt(1 - z * z) * math.sin(azimuth), z]
    )
    back = (eye - CENTRE) / np.linalg.norm(eye - CENTRE)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = np.stack([right, np.cross(back, right), back], 1), eye
    return c2w


def write_capture(root, n=10, H=6, W=8, channels=3, **top):
    """A capture as nerfstudio writes one: transforms.json with the `top` keys (default: shared
    fl_x, fl_y, cx, cy, w, h) and n frames in shuffled order, each naming images/f_<k>.png by its
    path without the extension for odd k. Returns (images {k: uint8 array}, the file's frames)."""
    rng = np.random.default_rng(n)
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    images, frames = {}, []
    for k in rng.permutation(n).tolist():
        images[k] = rng.integers(0, 256, (H, W, channels), dtype=np.uint8)
        imageio.imwrite(os.path.join(root, "images", f"f_{k:02d}.png"), images[k])
        name = f"images/f_{k:02d}" + ("" if k % 2 else ".png")
        frames.append({"file_path": name, "transform_matrix": capture_c2w(k).tolist()})
    meta = top or dict(fl_x=7.0, fl_y=7.5, cx=4.25, cy=2.75, w=W, h=H)
    with open(os.path.join(root, "transforms.json"), "w") as f:
        json.dump({**meta, "frames": frames}, f)
    return images, frames


def edit_capture(root, fn=None, **changes):
    """transforms.json with the top-level `changes` (None: the key removed) and fn(meta) applied."""
    path = os.path.join(root, "transforms.json")
    meta = json.load(open(path))
    for key, value in changes.items():
        meta.pop(key) if value is None else meta.update({key: value})
    if fn:
        fn(meta)
    json.dump(meta, open(path, "w"))


def all_splits(root, **kw):
    return {split: blender.load(str(root), split, 0, 1.0, **kw) for split in ("train", "val", "test")}


def test_capture_is_split_by_sorted_file_path_and_normalised_around_what_it_looks_at(tmp_path):
    images, frames = write_capture(tmp_path)
    assert [int(f["file_path"][9:11]) for f in frames] != list(range(10))  # the file's order is not the names'
    assert blender.is_capture(str(tmp_path)) and not blender.is_capture(str(tmp_path / "images"))
    views = all_splits(tmp_path)
    held = {"test": [0, 8], "val": [4], "train": [1, 2, 3, 5, 6, 7, 9]}
    assert {s: llff.splits(10)[s].tolist() for s in held} == held
    for split, ks in held.items():
        rgb, alphas, poses, (h, w, intrinsics, dist, ndc), depths = views[split]
        assert torch.equal(rgb, torch.from_numpy(np.stack([images[k] for k in ks]).astype(np.float32) / 255))
        assert torch.all(alphas == 1) and (h, w) == (6, 8) and dist is None and ndc is None and depths is None
        assert intrinsics.tolist() == [[7.0, 7.5, 4.25, 2.75]] * len(ks)
    order = [k for s in ("train", "val", "test") for k in held[s]]
    poses = torch.cat([views[s][2] for s in ("train", "val", "test")]).double().numpy()
    raw = np.stack([capture_c2w(k) for k in order])
    # cameras at an RMS radius of 1 from the origin, where every optical axis passes ...
    pos, axis = poses[:, :3, 3], poses[:, :3, 2]
    np.testing.assert_allclose(np.sqrt((pos**2).sum(-1).mean()), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.cross(pos, axis), 0.0, atol=1e-6)
    # ... by a similarity: distances scaled by 1 / the RMS radius about CENTRE, relative rotations kept
    scale = 1 / np.sqrt(((raw[:, :3, 3] - CENTRE) ** 2).sum(-1).mean())
    dist = lambda p: np.linalg.norm(p[:, None, :3, 3] - p[None, :, :3, 3], axis=-1)
    np.testing.assert_allclose(dist(poses), scale * dist(raw), atol=1e-6)
    rel = lambda p: np.transpose(p[:1, :3, :3], (0, 2, 1)) @ p[:, :3, :3]
    np.testing.assert_allclose(rel(poses), rel(raw), atol=1e-6)
    assert torch.equal(blender.load(str(tmp_path), "train", 0, 1.0, skip=3)[2], views["train"][2][::3])
    assert blender.main([str(tmp_path)]) == 0


def test_capture_intrinsics_shared_per_frame_and_from_the_angle(tmp_path):
    _, frames = write_capture(tmp_path)
    byname = {f["file_path"][:11]: f for f in frames}
    byname["images/f_01"].update(fl_x=9.0, fl_y=9.5, cx=3.0, cy=3.5)  # its own camera
    byname["images/f_02"].update(camera_angle_x=1.2, cy=2.0)  # its own focal length, the shared cx
    edit_capture(tmp_path, lambda m: m.update(frames=frames))
    intrinsics = blender.load(str(tmp_path), "train", 0, 1.0)[3][2].tolist()  # frames 1, 2, 3, 5, ...
    f = 4 / math.tan(0.6)
    assert intrinsics[:3] == [[9.0, 9.5, 3.0, 3.5], [f, f, 4.25, 2.0], [7.0, 7.5, 4.25, 2.75]]
    half = blender.load(str(tmp_path), "train", 4, 1.0)[3][2].tolist()
    assert half[0] == [4.5, 4.75, 1.5, 1.75] and half[2] == [3.5, 3.75, 2.125, 1.375]
    write_capture(tmp_path / "angles", camera_angle_x=1.0, camera_angle_y=0.8)
    fx, fy, cx, cy = blender.load(str(tmp_path / "angles"), "test", 0, 1.0)[3][2][0].tolist()
    assert (fx, fy, cx, cy) == pytest.approx((4 / math.tan(0.5), 3 / math.tan(0.4), 4.0, 3.0), rel=1e-12)


def test_capture_file_paths_without_an_extension(tmp_path):
    images, _ = write_capture(tmp_path)
    os.remove(tmp_path / "images" / "f_03.png")  # named "images/f_03": found as .jpg
    imageio.imwrite(tmp_path / "images" / "f_03.jpg", images[3])
    imageio.imwrite(tmp_path / "images" / "f_05.jpg", images[3])  # beside f_05.png, which comes first
    rgb = blender.load(str(tmp_path), "train", 0, 1.0)[0]  # frames 1, 2, 3, 5, ...
    assert torch.equal(rgb[2], torch.from_numpy(imageio.imread(tmp_path / "images" / "f_03.jpg") / 255).float())
    assert torch.equal(rgb[3], torch.from_numpy(images[5] / 255).float())
    os.rename(tmp_path / "images" / "f_03.jpg", tmp_path / "images" / "f_03.JPG")  # as a camera names it
    assert torch.equal(blender.load(str(tmp_path), "train", 0, 1.0)[0][2], rgb[2])
    os.remove(tmp_path / "images" / "f_03.JPG")
    missing = os.path.join(str(tmp_path), "images", "f_03.png")
    with pytest.raises(
        DataError,
        match=rf"{missing} not found \(nor .jpg, .jpeg, .PNG, .JPG, .JPEG\) \(frame \d of .*transforms.json\)",
    ):
        blender.load(str(tmp_path), "train", 0, 1.0)


def test_capture_distortion_and_camera_models(tmp_path):
    _, frames = write_capture(tmp_path)
    path = os.path.join(str(tmp_path), "transforms.json")
    edit_capture(tmp_path, lambda m: m.update(camera_model="OPENCV", k1=-0.05, k2=0.01, p1=0.001, p2=-0.002))
    k = {f["file_path"][:11]: n for n, f in enumerate(frames)}["images/f_02"]
    edit_capture(tmp_path, lambda m: m["frames"][k].update(k1=0.02, k3=-0.001))
    dist = blender.load(str(tmp_path), "train", 0, 1.0)[3][3]
    assert dist.dtype == torch.float64 and dist.tolist()[:3] == [
        [-0.05, 0.01, 0.001, -0.002, 0.0],
        [0.02, 0.01, 0.001, -0.002, -0.001],
        [-0.05, 0.01, 0.001, -0.002, 0.0],
    ]
    edit_capture(tmp_path, lambda m: m.update(k1=-0.9))  # folds the image
    with pytest.raises(DataError, match=rf"{re.escape(path)}: frame \d: its camera \(OPENCV.*folds the image"):
        blender.load(str(tmp_path), "train", 0, 1.0)
    edit_capture(tmp_path, lambda m: m.update(camera_model="PINHOLE", k1=0, k2=0, p1=0, p2=0))
    with pytest.raises(DataError, match=rf"{re.escape(path)}: frame {k}: k1=0.02, but a PINHOLE camera has no k1"):
        blender.load(str(tmp_path), "train", 0, 1.0)
    edit_capture(tmp_path, lambda m: m["frames"][k].update(k1=0, k3=0))
    assert blender.load(str(tmp_path), "train", 0, 1.0)[3][3] is None  # every term 0: no distortion
    edit_capture(tmp_path, camera_model="EQUIRECTANGULAR")
    with pytest.raises(DataError, match=rf'{re.escape(path)}: camera_model "EQUIRECTANGULAR" is not supported'):
        blender.load(str(tmp_path), "test", 0, 1.0)
    edit_capture(tmp_path, lambda m: m.update(camera_model="SIMPLE_RADIAL", k1=0.01))
    with pytest.raises(DataError, match="a SIMPLE_RADIAL camera has one focal length, but fx=7 and fy=7.5"):
        blender.load(str(tmp_path), "test", 0, 1.0)


def test_capture_fisheyes_as_instant_ngp_and_nerfstudio_write_them(tmp_path):
    """instant-ngp's colmap2nerf.py writes COLMAP's fisheyes as k1 k2 (k3 k4) with is_fisheye true and no
    camera_model, nerfstudio's ns-process-data as camera_model OPENCV_FISHEYE: both read as the equidistant
    lens (k1, k2, k3, k4), not as the radial-tangential lens their k1 k2 would be alone; what contradicts them
    is refused."""
    _, frames = write_capture(tmp_path)
    path = re.escape(os.path.join(str(tmp_path), "transforms.json"))
    edit_capture(tmp_path, is_fisheye=True, k1=-0.02, k2=0.003, p1=0.0, p2=0.0)  # colmap2nerf's RADIAL_FISHEYE
    dist = blender.load(str(tmp_path), "train", 0, 1.0)[3][3]
    assert dist.dtype == torch.float64 and dist.tolist() == [[-0.02, 0.003, 0.0, 0.0]] * 7
    edit_capture(tmp_path, is_fisheye=None, camera_model="OPENCV_FISHEYE", k3=-0.0004, k4=0.00003)
    assert blender.load(str(tmp_path), "train", 0, 1.0)[3][3].tolist() == [[-0.02, 0.003, -0.0004, 0.00003]] * 7
    edit_capture(tmp_path, k1=0.0, k2=0.0, k3=0.0, k4=0.0)  # an equidistant lens still, not a pinhole
    assert blender.load(str(tmp_path), "train", 0, 1.0)[3][3].tolist() == [[0.0] * 4] * 7
    for changes, words in [
        (dict(is_fisheye=True, camera_model="OPENCV"), "is_fisheye is true, but camera_model is OPENCV"),
        (dict(is_fisheye=False, camera_model="OPENCV_FISHEYE"), "is_fisheye is false, but camera_model is "
         "OPENCV_FISHEYE"),
        (dict(is_fisheye="yes", camera_model=None), 'is_fisheye is "yes", not true or false'),
        (dict(is_fisheye=True, p1=0.001), "p1=0.001, but a OPENCV_FISHEYE camera has no p1"),
        (dict(is_fisheye=None, p1=0.0, k4=0.001), "k4=0.001, but a OPENCV camera has no k4 (its distortion: k1, k2, "
         "p1, p2, k3; a fisheye's needs is_fisheye or camera_model OPENCV_FISHEYE)"),
    ]:  # fmt: skip
        edit_capture(tmp_path, **changes)
        with pytest.raises(DataError, match=rf"{path}: {re.escape(words)}"):
            blender.load(str(tmp_path), "train", 0, 1.0)
    k = {f["file_path"][:11]: n for n, f in enumerate(frames)}["images/f_02"]  # a training view
    edit_capture(tmp_path, lambda m: m["frames"][k].update(is_fisheye=True), k4=None)
    with pytest.raises(
        DataError, match=rf"{path}: frame \d+'s camera is .*: a split's frames are all fisheyes or none"
    ):
        blender.load(str(tmp_path), "train", 0, 1.0)


def test_capture_reads_instant_ngp_scale_offset_and_aabb_scale_but_does_not_apply_them(tmp_path):
    write_capture(tmp_path)
    before = all_splits(tmp_path)
    edit_capture(tmp_path, lambda m: m.update(aabb_scale=16, scale=0.5, offset=[0.5, 0.25, 0.5]))
    assert blender.read_split(str(tmp_path), "val")["ngp"] == {
        "scale": 0.5,
        "aabb_scale": 16.0,
        "offset": (0.5, 0.25, 0.5),
    }
    for split, views in all_splits(tmp_path).items():
        assert torch.equal(views[2], before[split][2])
    edit_capture(tmp_path, lambda m: m.update(offset=0.5))  # one number serves all three
    assert blender.read_split(str(tmp_path), "val")["ngp"]["offset"] == (0.5, 0.5, 0.5)
    path = os.path.join(str(tmp_path), "transforms.json")
    for key, bad, words in [
        ("scale", "big", '"big", not a number'),
        ("aabb_scale", 0, "must be a positive number"),
        ("offset", [1, 2], "one number or three"),
    ]:
        edit_capture(tmp_path, **{key: bad})
        with pytest.raises(DataError, match=rf"{re.escape(path)}: {key} .*{re.escape(words)}"):
            blender.load(str(tmp_path), "val", 0, 1.0)
        edit_capture(tmp_path, **{key: None})


def test_capture_of_rgba_images_keeps_alpha_and_bad_captures_name_the_file(tmp_path):
    images, frames = write_capture(tmp_path, channels=4)
    rgb, alphas = blender.load(str(tmp_path), "test", 0, 0.0)[:2]
    want = np.stack([images[0], images[8]]).astype(np.float32) / 255
    torch.testing.assert_close(alphas, torch.from_numpy(want[..., 3]))
    torch.testing.assert_close(rgb, torch.from_numpy(want[..., :3] * want[..., 3:]))
    os.remove(tmp_path / "images" / "f_08.png")
    with pytest.raises(DataError, match=rf"{re.escape(os.path.join(str(tmp_path), 'images', 'f_08.png'))} not found"):
        blender.load(str(tmp_path), "test", 0, 0.0)
    path = os.path.join(str(tmp_path), "transforms.json")
    edit_capture(tmp_path, lambda m: m["frames"].__setitem__(slice(3, None), []))
    with pytest.raises(DataError, match=rf"{re.escape(path)}: the val split of 3 frames is empty"):
        blender.load(str(tmp_path), "val", 0, 0.0)


def test_capture_file_paths_absolute_and_out_of_the_folder(tmp_path):
    images, frames = write_capture(tmp_path / "capture")
    shutil.move(tmp_path / "capture" / "images", tmp_path / "shared")
    for f in frames:  # as nerfstudio and instant-ngp write them for images kept elsewhere
        name = os.path.basename(f["file_path"])
        f["file_path"] = str(tmp_path / "shared" / name) if int(name[2:4]) % 3 else f"../shared/{name}"
    edit_capture(tmp_path / "capture", lambda m: m.update(frames=frames))
    rgb = blender.load(str(tmp_path / "capture"), "train", 0, 1.0)[0]
    order = [int(os.path.basename(p)[2:4]) for p in sorted(f["file_path"] for f in frames)]
    want = np.stack([images[order[i]] for i in llff.splits(10)["train"]]).astype(np.float32) / 255
    assert torch.equal(rgb, torch.from_numpy(want))


def test_capture_of_a_smaller_copy_of_the_images_scales_the_cameras_to_them(tmp_path):
    """w and h say the size the intrinsics are for: images half that size (a downscaled copy) have
    them halved; images of another shape are an error naming the file."""
    write_capture(tmp_path, W=8, H=6)
    edit_capture(tmp_path, fl_x=14.0, fl_y=15.0, cx=8.5, cy=5.5, w=16, h=12, k1=0.01)
    rgb, _, _, (h, w, intrinsics, dist, _), _ = blender.load(str(tmp_path), "val", 0, 1.0)
    assert (h, w) == (6, 8) and dist[0, 0].item() == 0.01
    np.testing.assert_allclose(intrinsics.numpy(), [[7.0, 7.5, 4.25, 2.75]], rtol=0, atol=1e-6)
    edit_capture(tmp_path, lambda m: m["frames"][0].update(w=8, h=6))  # a frame's own size wins
    k = int(json.load(open(tmp_path / "transforms.json"))["frames"][0]["file_path"][9:11])
    ks = [i for s in ("train", "val", "test") for i in llff.splits(10)[s]]
    got = torch.cat([v[3][2] for v in all_splits(tmp_path).values()])[ks.index(k)]
    np.testing.assert_allclose(got.numpy(), [14.0, 15.0, 8.5, 5.5], rtol=0, atol=1e-6)
    edit_capture(tmp_path, w=16, h=16)
    path = os.path.join(str(tmp_path), "transforms.json")
    with pytest.raises(DataError, match=rf"{re.escape(path)} says the images are 16x16 .* but .*f_04.png is 8x6"):
        blender.load(str(tmp_path), "val", 0, 1.0)


def test_capture_of_full_size_photographs_is_downsampled_a_frame_at_a_time(tmp_path):
    """At a small width, each frame is averaged down as it is read: the split is never held at full
    size (75 of a phone's 4032x3024 photographs would take 15 GB as float RGBA)."""
    write_capture(tmp_path, n=16, H=300, W=400)
    tracemalloc.start()
    try:
        rgb, alphas, _, (h, w, intrinsics, _, _), _ = blender.load(str(tmp_path), "train", 20, 0.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    frame = 300 * 400 * 4 * 4  # one image as float32 RGBA; the 12 training views at full size are 12 of these
    assert peak < 3 * frame, peak
    full = blender.load(str(tmp_path), "train", 0, 0.0)
    torch.testing.assert_close(rgb, full[0].reshape(12, 15, 20, 20, 20, 3).mean((2, 4)), rtol=0, atol=1e-6)
    assert (h, w) == (15, 20) and torch.all(alphas == 1)
    np.testing.assert_allclose(intrinsics.numpy(), full[3][2].numpy() / 20, rtol=1e-12)


def test_the_widest_a_capture_is_read_is_its_narrowest_frame(tmp_path):
    """scenes.widest, which caps a preset's res: the narrowest frame's width, though the file's first frame
    (frame 1) is twice as wide."""
    images, _ = write_capture(tmp_path, W=8, H=6)
    imageio.imwrite(tmp_path / "images" / "f_01.png", images[1].repeat(2, 0).repeat(2, 1))
    big = dict(fl_x=14.0, fl_y=15.0, cx=8.5, cy=5.5, w=16, h=12)
    edit_capture(tmp_path, lambda m: [f.update(big) for f in m["frames"] if f["file_path"][9:11] == "01"])
    assert json.load(open(tmp_path / "transforms.json"))["frames"][0]["file_path"].startswith("images/f_01")
    assert scenes.widest(str(tmp_path)) == 8


def test_capture_frames_of_different_sizes_are_averaged_to_the_narrowest(tmp_path):
    """Frames of one shape but several sizes (a camera's and a copy at twice its size, each with its own
    w and h) are read at the narrowest frame's width, each with its intrinsics scaled to it; another
    shape is an error naming both files."""
    images, _ = write_capture(tmp_path, W=8, H=6)
    for k in (2, 6):  # training frames, each pixel written 2x2
        imageio.imwrite(tmp_path / "images" / f"f_{k:02d}.png", images[k].repeat(2, 0).repeat(2, 1))
    big = dict(fl_x=14.0, fl_y=15.0, cx=8.5, cy=5.5, w=16, h=12)
    edit_capture(tmp_path, lambda m: [f.update(big) for f in m["frames"] if f["file_path"][9:11] in ("02", "06")])
    views = all_splits(tmp_path)
    rgb, _, _, (h, w, intrinsics, _, _), _ = views["train"]  # frames 1, 2, 3, 5, 6, 7, 9
    assert (h, w) == (6, 8) and all(v[3][:2] == (6, 8) for v in views.values())
    assert torch.equal(rgb, torch.from_numpy(np.stack([images[k] for k in (1, 2, 3, 5, 6, 7, 9)]) / 255).float())
    assert intrinsics.tolist() == [[7.0, 7.5, 4.25, 2.75]] * 7
    imageio.imwrite(tmp_path / "images" / "f_06.png", np.zeros((12, 12, 3), np.uint8))
    with pytest.raises(DataError, match=r"f_\d\d.png is 8x6 but .*f_06.png is 12x12: .* one aspect ratio per capture"):
        blender.load(str(tmp_path), "test", 0, 1.0)
