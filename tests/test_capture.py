"""data/capture.py: a video's frames chosen by sharpness; photos turned upright and checked to be one size;
the built-in scene's shapes under a texture, photographed from 24 known cameras and filmed, posed by pycolmap
and read back as the trainer reads them (every view registered, rotations within 1 degree and centres within
1% of the cameras' extent after a similarity alignment); and every kind of bad input one error line, exit
code 2, with nothing left in OUT_DIR or beside it."""

import json
import math
import os
import subprocess
import sys

import imageio_ffmpeg
import numpy as np
import pytest
import torch
from PIL import Image

from conftest import ROOT
from data import DataError, capture, colmap
from data.builtin import prepare

needs_pycolmap = pytest.mark.skipif(capture.pycolmap is None, reason="pycolmap not installed")
N, W, H = 24, 160, 120  # views and their size: SfM in seconds, and enough texture for SIFT at this size


def texture(p):
    """Colours [R, 3] in [0, 1] of points p [R, 3]: 64 random waves through space, 3 to 40 cycles per 2 pi
    units, mostly grey, squashed by tanh into blobs with edges that SIFT finds at any scale."""
    rng = np.random.default_rng(0)
    k = rng.normal(size=(64, 3))
    freq = np.exp(rng.uniform(math.log(3), math.log(40), 64))
    k *= (freq / np.linalg.norm(k, axis=1))[:, None]
    amp = (rng.normal(size=(64, 1)) + 0.3 * rng.normal(size=(64, 3))) * np.sqrt(3 / freq)[:, None]
    amp /= np.linalg.norm(amp, axis=0)
    return 0.5 + 0.5 * np.tanh(1.5 * np.sin(p @ k.T + rng.uniform(0, 2 * np.pi, 64)) @ amp)


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """The built-in scene's shapes on a floor 5 wide, textured, seen by N cameras walked once around them
    (radius 3.2, 2.1 to 2.3 above the floor's top, looking at the origin), W x H through a 60-degree pinhole:
    an LLFF scene of them (images/v0.png .. v23.png: names that sort otherwise as strings and as numbers),
    its images [N, H, W, 3] uint8 and its cameras [N, 4, 4] (camera-to-world, OpenGL axes)."""
    root = tmp_path_factory.mktemp("textured")
    rng = np.random.default_rng(1)
    f = 0.5 * W / math.tan(0.5 * prepare.AROUND_FOV)
    c2ws = []
    for k in range(N):
        azimuth = 2 * math.pi * (k + rng.uniform(-0.25, 0.25)) / N
        c2ws.append(prepare.look_at([3.2 * math.cos(azimuth), 3.2 * math.sin(azimuth), 2.2 + rng.uniform(-0.1, 0.1)]))
    # every view's rays at once: a few large tensors, not many small ones
    o, d = (torch.cat(x) for x in zip(*[prepare.pinhole_rays(c2w, W, H, f, (W / 2, H / 2)) for c2w in c2ws]))
    floor = ((-2.5, -2.5, -1.3), (2.5, 2.5, -0.96))
    hits = [prepare.hit_sphere(o, d, c, r)[0] for c, r, _ in prepare.SPHERES]
    hits += [prepare.hit_box(o, d, lo, hi)[0] for lo, hi, _ in prepare.BOXES] + [prepare.hit_box(o, d, *floor)[0]]
    t = torch.stack(hits).min(0).values
    hit = torch.isfinite(t)
    p = (o + torch.where(hit, t, 0.0)[:, None] * d).numpy()
    rgb = np.where(hit.numpy()[:, None], texture(p), 0.5)  # beyond the floor: grey
    imgs = list((rgb.reshape(N, H, W, 3) * 255 + 0.5).astype(np.uint8))
    depths = [z[seen] for z, seen in zip(t.numpy().reshape(N, -1), hit.numpy().reshape(N, -1))]  # z: d is 1 deep
    names = [f"v{k}" for k in range(N)]
    os.makedirs(root / "images")
    for name, img in zip(names, imgs):
        Image.fromarray(img).save(root / "images" / f"{name}.png")
    rows = sorted(range(N), key=lambda k: names[k])  # LLFF's rows are its images sorted as strings
    prepare.write_llff(str(root), [names[k] for k in rows], [imgs[k] for k in rows], torch.stack(c2ws)[rows],
                       [depths[k] for k in rows], f)  # fmt: skip
    return root, np.stack(imgs), torch.stack(c2ws).numpy()


def check_poses(out, truth):
    """The capture in out, as the COLMAP reader reads it, against the cameras truth (of its image names):
    every view's rotation within 1 degree and centre within 1% of the extent."""
    scene = colmap.read(str(out))
    rot, centre = capture.pose_errors(scene["poses"], np.stack([truth(n) for n in scene["names"]]))
    assert rot.max() < 1.0 and centre.max() < 0.01, (rot.max(), centre.max())
    return scene


def leaves_nothing(out):
    """Neither out nor a temporary folder beside it exists."""
    assert not os.path.exists(out)
    assert not [n for n in os.listdir(os.path.dirname(out)) if n.startswith(f".{os.path.basename(out)}.")]


def error(capsys, argv, words):
    """main(argv) in-process: exit code 2, its one error line (after any progress bars) holding words."""
    assert capture.main([str(a) for a in argv]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and all(w in err[0] for w in words), err
    return err[0]


def blurred(img, width=7):
    """img [H, W, 3] uint8 smeared sideways over `width` pixels, as a camera moving during the exposure."""
    pad = np.pad(img.astype(np.float64), ((0, 0), (width // 2, width // 2), (0, 0)), mode="edge")
    return (sum(pad[:, k : k + img.shape[1]] for k in range(width)) / width + 0.5).astype(np.uint8)


def write_video(path, frames, fps=10):
    """frames [n, H, W, 3] uint8 as an H.264 video."""
    h, w = frames.shape[1:3]
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, quality=9, macro_block_size=8)
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()


# ----------------------------------------------------------------------------- frames, photos, the alignment
def test_sharpest_of_each_window():
    rng = np.random.default_rng(0)
    sharp = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    kinds = rng.integers(0, 3, 10)  # which of each window's 3 frames is sharp
    frames = [sharp if j == kinds[w] else blurred(sharp, 3 + 2 * j) for w in range(10) for j in range(3)]
    assert capture.sharpness(sharp) > 4 * capture.sharpness(blurred(sharp, 3))
    chosen = [i for i, _, _ in capture.sharpest(iter(frames), 30, 10)]
    assert chosen == [3 * w + kinds[w] for w in range(10)]
    # a count that fell short: frames past it join the last window; fewer frames than windows: every frame
    frames = [blurred(sharp, 7)] * 12
    frames[1] = frames[4] = frames[10] = sharp
    frames[7] = blurred(sharp, 3)  # the sharpest of the last window as counted: frame 10 past the count is sharper
    assert [i for i, _, _ in capture.sharpest(iter(frames), 9, 3)] == [1, 4, 10]
    assert [i for i, _, _ in capture.sharpest(iter(frames[:5]), 5, 10)] == [0, 1, 2, 3, 4]


def test_photos_upright_and_one_size(tmp_path):
    y, x = np.mgrid[0:30, 0:40]
    img = np.stack([x * 6, y * 8, np.full_like(x, 128)], -1).astype(np.uint8)  # smooth: JPEG keeps it, turned or not
    src, dst = tmp_path / "photos", tmp_path / "images"
    os.makedirs(src)
    os.makedirs(dst)
    Image.fromarray(img).save(src / "a.png")
    exif = Image.Exif()
    exif[0x0112] = 6  # stored turned a quarter: to be shown turned 90 degrees clockwise
    exif[0x920A] = 4.2  # a focal length, kept
    Image.fromarray(np.rot90(img)).save(src / "b.jpg", quality=100, exif=exif)
    Image.fromarray(img).save(src / "c.webp", lossless=True)
    made = capture.copy_photos(str(src), ["a.png", "b.jpg", "c.webp"], str(dst))
    assert made["size"] == [40, 30] and [f["name"] for f in made["frames"]] == ["a.png", "b.jpg", "c.png"]
    assert open(src / "a.png", "rb").read() == open(dst / "a.png", "rb").read()  # upright: copied as it is
    with Image.open(dst / "b.jpg") as b:
        assert b.size == (40, 30) and b.getexif().get(0x0112) is None and b.getexif()[0x920A] == 4.2
        assert np.abs(np.asarray(b, np.float64) - img).mean() < 4  # JPEG's loss alone: turned the right way
    assert (np.asarray(Image.open(dst / "c.png")) == img).all()
    Image.fromarray(np.rot90(img)).save(src / "d.png")  # the same size turned, and no orientation to undo it
    os.makedirs(tmp_path / "again")
    with pytest.raises(DataError, match=r"d.png is 30x40 but .*a.png is 40x30 \(EXIF orientation applied\)"):
        capture.copy_photos(str(src), ["a.png", "b.jpg", "d.png"], str(tmp_path / "again"))


def rotations(rng, n):
    """n random rotations [n, 3, 3]."""
    q = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    return q * np.sign(np.linalg.det(q))[:, None, None]


def test_pose_errors():
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (8, 1, 1))
    poses[:, :3, :3] = rotations(rng, 8)
    poses[:, :3, 3] = rng.normal(size=(8, 3))
    R = rotations(rng, 1)[0]
    moved = poses.copy()  # the same cameras in another world: s R x + t
    moved[:, :3, :3] = R @ poses[:, :3, :3]
    moved[:, :3, 3] = 2.5 * poses[:, :3, 3] @ R.T + [1.0, -2.0, 3.0]
    rot, centre = capture.pose_errors(poses, moved)
    assert rot.max() < 1e-5 and centre.max() < 1e-12
    a = math.radians(2.0)  # one camera turned 2 degrees about its own axis
    moved[3, :3, :3] = moved[3, :3, :3] @ np.array(
        [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
    )
    rot, _ = capture.pose_errors(poses, moved)
    common = math.degrees(math.atan2(math.sin(a), 7 + math.cos(a)))  # the 8 orientations' chordal mean turns so far
    assert abs(rot[3] - (2.0 - common)) < 1e-6 and np.abs(np.delete(rot, 3) - common).max() < 1e-6, rot


# ----------------------------------------------------------------------------- posed by pycolmap
@needs_pycolmap
def test_photos_posed(views, tmp_path, capsys):
    root, _, c2ws = views
    out = tmp_path / "capture"
    assert capture.main([str(root / "images"), str(out), "--reference", str(root)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == f"train: python nerf_single.py --preset capture-cpu --scene_dir {out}"
    report = json.load(open(out / "capture.json"))
    assert report["registered"] == {"images": N, "of": N, "fraction": 1.0} and report["dropped"] == []
    assert report["matching"] == f"exhaustive, {N * (N - 1) // 2} pairs" and report["camera"].startswith(
        "SIMPLE_RADIAL"
    )
    ref = report["reference"]  # matched by name
    assert ref["views"] == N and ref["rotation_error_deg"]["max"] < 1.0 and ref["centre_error"]["max"] < 0.01
    scene = check_poses(out, lambda name: c2ws[int(name[1:-4])])  # vK.png
    f = 0.5 * W / math.tan(0.5 * prepare.AROUND_FOV)
    assert abs(scene["intrinsics"][0, 0] / f - 1) < 0.02, scene["intrinsics"][0]
    assert sorted(os.listdir(out)) == ["capture.json", "images", "sparse"]
    assert sorted(os.listdir(out / "images")) == sorted(f"v{k}.png" for k in range(N))
    assert os.listdir(tmp_path) == ["capture"]


@needs_pycolmap
def test_video_posed(views, tmp_path, capsys):
    root, imgs, c2ws = views
    rng = np.random.default_rng(2)
    sharp = rng.integers(0, 2, N)  # each view filmed twice, once blurred: which is sharp
    film = np.stack([img if j == sharp[k] else blurred(img) for k, img in enumerate(imgs) for j in range(2)])
    write_video(tmp_path / "walk.mp4", film)
    out = tmp_path / "capture"
    assert capture.main([str(tmp_path / "walk.mp4"), str(out), "--frames", str(N)]) == 0
    report = json.load(open(out / "capture.json"))
    chosen = [f["frame"] for f in report["input"]["frames"]]
    assert chosen == [2 * k + sharp[k] for k in range(N)] and report["input"]["video_frames"] == 2 * N
    assert report["registered"]["images"] == N and report["matching"].startswith("sequential")
    assert sorted(os.listdir(out / "images")) == [capture.frame_name(i) for i in chosen]
    check_poses(out, lambda name: c2ws[int(name[6:12]) // 2])  # frame_NNNNNN.jpg: frames 2k and 2k + 1 see view k
    # --reference matches a video's frame k with the reference's k-th view in the natural order of its names
    ref = capture.reference_cameras(str(root))
    natural = np.argsort([int(n[1:-4]) for n in ref["names"]])  # v0, v1, v2, ..., where strings sort v0, v1, v10
    frames = {"names": [capture.frame_name(k) for k in range(N)], "poses": ref["poses"][natural]}
    assert capture.compare(frames, ref, video=True)["rotation_error_deg"]["max"] < 1e-5
    with pytest.raises(DataError, match="0 of the capture's views are the reference's"):
        capture.compare(frames, ref, video=False)  # photos are matched by name


# ----------------------------------------------------------------------------- bad input
def test_no_pycolmap(tmp_path):
    """Without pycolmap the trainer imports, and the script, run as `python data/capture.py` runs it (its
    folder first on the path), says how to install it."""
    os.makedirs(tmp_path / "blocker")
    (tmp_path / "blocker" / "pycolmap.py").write_text("raise ImportError('not installed')\n")
    code = (
        "import runpy, sys; import nerf_single; sys.path.insert(0, 'data'); "
        f"sys.argv = ['data/capture.py', {str(tmp_path)!r}, {str(tmp_path / 'out')!r}]; "
        "runpy.run_path('data/capture.py', run_name='__main__')"
    )
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "blocker"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env)
    assert r.returncode == 2 and r.stderr.splitlines() == [
        "error: pycolmap is not installed: pip install -r requirements-capture.txt (or pip install pycolmap)"
    ], r.stderr
    leaves_nothing(str(tmp_path / "out"))


@needs_pycolmap
def test_bad_input(views, tmp_path, capsys):
    root, imgs, _ = views
    out = tmp_path / "out"
    error(capsys, [tmp_path / "missing.mp4", out], ["missing.mp4 not found"])
    (tmp_path / "notes.txt").write_text("not a video")
    error(capsys, [tmp_path / "notes.txt", out], ["notes.txt is neither a video ffmpeg reads nor a folder of images"])
    error(capsys, [root / "images" / "v0.png", out], ["v0.png is one photo"])
    os.makedirs(tmp_path / "empty")
    error(capsys, [tmp_path / "empty", out], ["holds 0 photos", "at least 10"])
    error(capsys, [root / "images", out, "--frames", "30"], ["--frames chooses a video's frames"])
    error(capsys, [root / "images", out, "--reference", tmp_path / "empty"], ["empty", "is empty"])
    heic = tmp_path / "heic"
    os.makedirs(heic)
    (heic / "IMG_1.HEIC").write_bytes(b"\0\0\0\x18ftypheic")
    error(capsys, [heic, out], ["IMG_1.HEIC is HEIC", "convert them to JPEG"])
    write_video(tmp_path / "short.mp4", imgs[:5])
    error(capsys, [tmp_path / "short.mp4", out], ["short.mp4 has 5 frames: too short", "at least 10"])
    error(capsys, [tmp_path / "short.mp4", out, "--frames", "5"], ["--frames 5", "at least 10"])
    leaves_nothing(str(out))
    os.makedirs(out)
    (out / "keep.txt").write_text("mine")
    error(capsys, [root / "images", out], ["already exists and is not an empty folder"])
    assert os.listdir(out) == ["keep.txt"]


@needs_pycolmap
def test_too_few_register(tmp_path, capsys):
    """A blank wall: no features, no model, nothing written."""
    wall = tmp_path / "wall"
    os.makedirs(wall)
    for k in range(10):
        Image.fromarray(np.full((48, 64, 3), 120 + k, np.uint8)).save(wall / f"w{k}.png")
    out = tmp_path / "out"
    error(capsys, [wall, out], ["0 of 10 views registered (at least 10 must)", "walk around the scene"])
    leaves_nothing(str(out))
