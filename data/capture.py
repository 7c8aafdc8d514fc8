"""From a video or a folder of photos to a capture the trainer reads: frames, poses by pycolmap, a report.

    python data/capture.py clip.mp4 data/mycapture      # prints the command that trains on data/mycapture
    python data/capture.py photos/ data/mycapture --camera_model OPENCV

pycolmap (pip install -r requirements-capture.txt) brings COLMAP's SIFT, matching and mapping; only this
script needs it, the trainer never does. INPUT is either

  - a video (any ffmpeg reads, through imageio-ffmpeg, its rotation applied): split into --frames windows
    of equal length (every frame where it has fewer), the sharpest frame of each kept (the variance of its
    grey image's Laplacian, which motion blur and defocus lower), written as images/frame_NNNNNN.jpg, NNNNNN
    its frame number from 0; matched sequentially (each frame with the next OVERLAP and those 2^k after it,
    COLMAP's sequential matching, and the first OVERLAP with the last: a walk around its object ends where
    it began);
  - or a folder of photos (JPEG, PNG and what else Pillow reads; HEIC is refused with how to convert it),
    one camera's, of one size once their EXIF orientation is applied: written to images/ under their own
    names, as they are where they are upright JPEG or PNG, else turned upright (JPEG keeps its EXIF, less the
    orientation) or as PNG, so that COLMAP and the readers see the same pixels (the readers do not apply an
    orientation); matched exhaustively up to EXHAUSTIVE photos, sequentially in the order of their names
    beyond.

Poses: SIFT (on the GPU where the installed pycolmap has CUDA), one camera shared by every image
(--camera_model, SIMPLE_RADIAL by default), incremental mapping, and of the models the mapper makes the one
that registers the most images; the images it leaves out are removed. OUT_DIR is then a COLMAP capture
(data/colmap.py reads it, the trainer as `--scene_dir OUT_DIR`): images/, the model in sparse/0/, and
capture.json, the report that is also printed: the frames extracted (a video's with their numbers and
sharpness), registered / total, the mean reprojection error, the frames dropped and why, each stage's time.
With --reference, a capture of the same views with known poses (LLFF or COLMAP layout), it adds each
camera's rotation and centre error after a similarity alignment (align): photos matched by name, a video's
frame k with the reference's k-th view in the natural order of its names (IMG_2 before IMG_10).

Everything is made in a temporary folder beside OUT_DIR (.NAME.PID.tmp), checked by the COLMAP reader,
synced and renamed to OUT_DIR at the end: bad input, a failure or a signal (Ctrl-C, SIGTERM, SIGHUP: exit
code 128 + its number, once the pycolmap call under way returns) leaves OUT_DIR as it was; a crash leaves
that folder, which may be removed. Bad input is one error line, exit code 2: no pycolmap, an INPUT that is
neither a video nor a folder of images, a video of fewer than MIN_VIEWS frames, photos of mixed sizes, a
capture of which fewer than half the views (or MIN_VIEWS) register, an OUT_DIR that holds anything.
"""

import argparse
import json
import math
import os
import re
import shlex
import shutil
import signal
import sys
import time

import imageio_ffmpeg
import numpy as np
import torch
from PIL import Image, ImageOps
from tqdm import tqdm

if __package__ in (None, ""):  # run as a script: the project root holds the data package
    import project_root  # noqa: F401
from data import DataError, colmap, layout, llff, script  # noqa: E402

try:
    import pycolmap
except ImportError:  # refused in main with the command that installs it: the readers never need it
    pycolmap = None

FRAMES = 150  # frames kept from a video, by default
MIN_VIEWS = 10  # the fewest views a capture is made of, and the fewest that must register
EXHAUSTIVE = 200  # photos matched every one with every other up to this many (n^2 / 2 pairs)
OVERLAP = 10  # sequential matching: each image with the next 10 and those 2^k after it (COLMAP's default)
SIFT_SIZE = 3200  # SIFT on images downscaled to at most this (COLMAP's default); keypoints at full size
JPEG_QUALITY = 95  # a video's frames, and photos turned upright
CHUNKS = 20  # the features and the matches computed in at most this many calls, for the progress bars ...
LEAST_IMAGES, LEAST_PAIRS = 10, 100  # ... of at least these many each: a call costs about 0.06 s more
PHOTOS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp", ".bmp", ".avif")
HEIC = (".heic", ".heif")
UPRIGHT = (None, 1)  # EXIF orientations that need no turning (none, or the first)
INSTALL = "pip install -r requirements-capture.txt"


# ----------------------------------------------------------------------------- a video's frames
def sharpness(rgb):
    """The variance of the Laplacian of an image's grey [H, W] (rgb [H, W, 3] uint8): blur lowers it."""
    g = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    lap = g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:] - 4 * g[1:-1, 1:-1]
    return float(lap.var())


def sharpest(frames, total, n):
    """The sharpest of each of n windows of equal length (to a frame) over `total` frames (every frame where
    total <= n), as (frame number, sharpness, frame) in order, each as soon as its window ends: frames (an
    iterable of [H, W, 3] uint8) is read once, as a video streams, and one frame is held at a time. Frames
    past `total` (a count that fell short) join the last window."""
    n = min(n, total)
    best, window = None, 0
    for i, frame in enumerate(frames):
        w = min(i * n // total, n - 1)
        if best is not None and w != window:
            yield best
            best = None
        window = w
        s = sharpness(frame)
        if best is None or s > best[1]:
            best = (i, s, frame)
    if best is not None:
        yield best


def frame_name(number):
    """The file of a video's frame: its number, padded so that names sort as numbers (to a million frames)."""
    return f"frame_{number:06d}.jpg"


def video_frames(video, images, n):
    """Write the sharpest frame of each of n windows of `video` to `images` (sharpest); the report's part."""
    try:
        total, seconds = imageio_ffmpeg.count_frames_and_secs(video)
    except (OSError, RuntimeError):
        raise DataError(f"{video} is neither a video ffmpeg reads nor a folder of images") from None
    if total < MIN_VIEWS:
        raise DataError(
            f"{video} has {total} frames: too short, a capture needs at least {MIN_VIEWS} views (film the scene "
            f"for several seconds, walking around it)"
        )
    reader = imageio_ffmpeg.read_frames(video)
    chosen = []
    try:
        meta = next(reader)
        width, height = meta["size"]
        frames = (np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader)
        for number, s, frame in tqdm(sharpest(frames, total, n), total=min(n, total), desc="frames", unit="frame"):
            Image.fromarray(frame).save(os.path.join(images, frame_name(number)), quality=JPEG_QUALITY)
            chosen.append({"name": frame_name(number), "frame": number, "sharpness": round(s, 2)})
    finally:
        reader.close()  # stops ffmpeg
    return {
        "video_frames": total,
        "fps": meta["fps"],
        "seconds": seconds,
        "size": [width, height],
        "frames": chosen,
        "skipped": f"{total - len(chosen)} frames, each less sharp than the one kept in its window",
    }


# ----------------------------------------------------------------------------- a folder of photos
def photo_files(folder):
    """The photos of a folder (PHOTOS, any case, hidden files left out), sorted by name; HEIC refused."""
    names = sorted(n for n in os.listdir(folder) if not n.startswith(".") and os.path.isfile(os.path.join(folder, n)))
    heic = [n for n in names if n.lower().endswith(HEIC)]
    if heic:
        raise DataError(
            f"{os.path.join(folder, heic[0])} is HEIC ({len(heic)} such photos), which Pillow does not read: "
            f"convert them to JPEG first (macOS: sips -s format jpeg IN.HEIC --out OUT.jpg; Linux: heif-convert "
            f"IN.HEIC OUT.jpg, of libheif), or have the phone take JPEG (iPhone: Settings > Camera > Formats > "
            f"Most Compatible)"
        )
    photos = [n for n in names if n.lower().endswith(PHOTOS)]
    if len(photos) < MIN_VIEWS:
        raise DataError(
            f"{folder} holds {len(photos)} photos ({', '.join(PHOTOS)}): a capture needs at least {MIN_VIEWS}"
        )
    return photos


def copy_photos(folder, names, images):
    """Write the photos to `images` as the module says (upright, JPEG or PNG), checked to be one size once
    upright; the report's part."""
    written, size = [], None
    for name in tqdm(names, desc="photos", unit="photo"):
        src = os.path.join(folder, name)
        try:
            im = Image.open(src)
        except Exception as e:
            raise DataError(f"{src} cannot be read as an image ({type(e).__name__}): is it truncated?") from None
        with im:
            turn = im.getexif().get(0x0112) not in UPRIGHT  # the orientation tag
            upright = ImageOps.exif_transpose(im) if turn else im
            if size is not None and upright.size != size:
                raise DataError(
                    f"{src} is {upright.size[0]}x{upright.size[1]} but {os.path.join(folder, names[0])} is "
                    f"{size[0]}x{size[1]} (EXIF orientation applied): the photos of one capture are one "
                    f"camera's, of one size: leave out or crop the others"
                )
            size = upright.size
            jpeg = im.format in ("JPEG", "MPO")  # MPO: a phone's JPEG with a preview appended
            out = name if jpeg or im.format == "PNG" else os.path.splitext(name)[0] + ".png"
            dst = os.path.join(images, out)
            if os.path.exists(dst):
                raise DataError(f"{src} would be written as {out}, as another photo is: rename one of them")
            if not turn and (jpeg or im.format == "PNG"):
                shutil.copyfile(src, dst)  # the file as it is: its EXIF focal length helps COLMAP's first guess
            elif jpeg:
                upright.save(dst, quality=JPEG_QUALITY, exif=upright.info.get("exif", b""))
            else:
                keep = upright.mode in ("L", "LA", "RGB", "RGBA", "I;16")
                (upright if keep else upright.convert("RGBA" if "A" in upright.mode else "RGB")).save(dst)
        written.append({"name": out} if out == name else {"name": out, "photo": name})
    return {"photos": len(names), "size": list(size), "frames": written}


# ----------------------------------------------------------------------------- poses
def chunks(items, least):
    """items in at most CHUNKS runs of at least `least` (the last may be shorter)."""
    step = max(least, math.ceil(len(items) / CHUNKS))
    return [items[k : k + step] for k in range(0, len(items), step)]


def reconstruct(work, sequential, camera_model):
    """SIFT, matching and incremental mapping of work/images in work/database.db (the module says how):
    the model that registers the most images, each stage's time, the pairs matched and the models' sizes."""
    pycolmap.logging.minloglevel = 2  # COLMAP's errors alone: the bars say how far it has come
    images, db = os.path.join(work, "images"), os.path.join(work, "database.db")
    names = sorted(os.listdir(images))
    times = {}
    t = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = SIFT_SIZE
    with tqdm(total=len(names), desc="features", unit="image") as bar:
        for chunk in chunks(names, LEAST_IMAGES):
            pycolmap.extract_features(db, images, chunk, pycolmap.CameraMode.SINGLE, reader, extraction)
            with pycolmap.Database.open(db) as database:  # the camera the first images made, for every image
                reader.existing_camera_id = database.read_all_cameras()[0].camera_id
            bar.update(len(chunk))
    times["features"] = time.perf_counter() - t

    t = time.perf_counter()
    with pycolmap.Database.open(db) as database:
        name = {im.image_id: im.name for im in database.read_all_images()}
        pairs = (
            pycolmap.SequentialPairGenerator(pycolmap.SequentialPairingOptions(overlap=OVERLAP), database)
            if sequential
            else pycolmap.ExhaustivePairGenerator(pycolmap.ExhaustivePairingOptions(), database)
        ).all_pairs()
    if sequential:  # and the first OVERLAP with the last: a walk around its object ends where it began
        ids = sorted(name, key=name.get)
        have = {frozenset(ab) for ab in pairs}
        pairs += [(a, b) for a in ids[:OVERLAP] for b in ids[-OVERLAP:] if a != b and frozenset((a, b)) not in have]
    pairing = pycolmap.ImportedPairingOptions(match_list_path=os.path.join(work, "pairs.txt"))
    with tqdm(total=len(pairs), desc="matching", unit="pair") as bar:
        for chunk in chunks(pairs, LEAST_PAIRS):
            with open(pairing.match_list_path, "w") as f:
                f.write("".join(f"{name[a]} {name[b]}\n" for a, b in chunk))
            pycolmap.match_image_pairs(db, pairing_options=pairing)
            bar.update(len(chunk))
    times["matching"] = time.perf_counter() - t

    t = time.perf_counter()
    options = pycolmap.IncrementalPipelineOptions(random_seed=0)
    with tqdm(total=len(names), desc="mapping", unit="image") as bar:
        models = pycolmap.incremental_mapping(
            db,
            images,
            os.path.join(work, "models"),
            options,
            initial_image_pair_callback=lambda: bar.update(2),
            next_image_callback=lambda: bar.update(),
        )
    times["mapping"] = time.perf_counter() - t
    sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
    best = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
    return best, times, len(pairs), sizes


# ----------------------------------------------------------------------------- against known poses
def align(poses, reference):
    """The similarity x -> s R x + t that takes cameras poses [N, 4, 4] (camera-to-world) onto reference
    [N, 4, 4], as (s, R, t): R the rotation nearest every reference orientation times the transpose of the
    camera's (their chordal mean), then s and t the least-squares fit of the centres. The centres alone
    (Umeyama's fit) turn the world to follow any bend in the recovered path: on juicebox 0.39 degrees from
    the orientations' rotation (docs/results.md section 26)."""
    U, _, Vt = np.linalg.svd((reference[:, :3, :3] @ np.swapaxes(poses[:, :3, :3], 1, 2)).sum(0))
    R = (U * [1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt  # a rotation, not a reflection
    c, cr = poses[:, :3, 3], reference[:, :3, 3]
    a, b = (c - c.mean(0)) @ R.T, cr - cr.mean(0)
    s = (a * b).sum() / (a**2).sum()
    return s, R, cr.mean(0) - s * R @ c.mean(0)


def pose_errors(poses, reference):
    """Each camera's rotation error (degrees) and centre error (a fraction of the extent of the reference's
    centres: the largest distance between two) of camera-to-world poses [N, 4, 4] against reference
    [N, 4, 4], after the similarity that takes them onto the reference (align)."""
    s, R, t = align(poses, reference)
    cr = reference[:, :3, 3]
    extent = np.linalg.norm(cr[:, None] - cr[None], axis=-1).max()
    centre = np.linalg.norm(s * poses[:, :3, 3] @ R.T + t - cr, axis=-1) / extent
    turn = np.swapaxes(reference[:, :3, :3], 1, 2) @ R @ poses[:, :3, :3]
    cos = (np.trace(turn, axis1=1, axis2=2) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), centre


def natural(name):
    """A name's sort key with its numbers as numbers: IMG_2 before IMG_10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def reference_cameras(reference):
    """The cameras of the capture `reference` (LLFF or COLMAP layout), as its reader normalises them."""
    kind = layout(reference)
    if kind not in ("llff", "colmap"):
        raise DataError(f"--reference {reference} is a {kind} scene: give a capture in the LLFF or COLMAP layout")
    return (llff if kind == "llff" else colmap).cameras(reference)


def compare(capture, ref, video):
    """The report's part on the capture's cameras (colmap.cameras) against the reference's (reference_cameras):
    photos matched by name; a video's frame k with the reference's k-th view in the natural order of its
    names, as a video made of those images holds them."""
    index = {n: i for i, n in enumerate(ref["names"])}
    if video:
        index = {frame_name(k): index[n] for k, n in enumerate(sorted(ref["names"], key=natural))}
    ours = [i for i, n in enumerate(capture["names"]) if n in index]
    if len(ours) < 3:
        raise DataError(f"--reference: {len(ours)} of the capture's views are the reference's (3 are needed)")
    rot, centre = pose_errors(capture["poses"][ours], ref["poses"][[index[capture["names"][i]] for i in ours]])
    return {
        "views": len(ours),
        "rotation_error_deg": {"mean": float(rot.mean()), "max": float(rot.max())},
        "centre_error": {"mean": float(centre.mean()), "max": float(centre.max()), "of": "the reference's extent"},
    }


# ----------------------------------------------------------------------------- the command line
class Stopped(Exception):
    """A signal that ends the script (Ctrl-C, SIGTERM, SIGHUP): raised where Python next runs, so that
    the temporary folder is removed."""


def stop(signum, frame):
    raise Stopped(signum)


def sync(path):
    """A file's bytes, or a folder's entries (where the system syncs folders), on disk."""
    if not os.path.isdir(path):
        with open(path, "rb+") as f:
            os.fsync(f.fileno())
    elif hasattr(os, "O_DIRECTORY"):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        os.fsync(fd)
        os.close(fd)


def summary(report):
    """The report in a few lines."""
    src = report["input"]
    if "video_frames" not in src:
        made = f"{src['photos']} photos of {src['size'][0]}x{src['size'][1]}"
    elif len(src["frames"]) == src["video_frames"]:
        made = f"every frame of {src['video_frames']} ({src['fps']:g} fps)"
    else:
        made = f"{len(src['frames'])} frames of {src['video_frames']} ({src['fps']:g} fps), the sharpest of each window"
    reg = report["registered"]
    lines = [
        f"{made}: {reg['images']} of {reg['of']} registered ({reg['fraction']:.1%}), mean reprojection error "
        f"{report['mean_reprojection_error_px']:.3f} px, {report['points']} points; {report['camera']}",
        "not registered: " + (", ".join(d["name"] for d in report["dropped"]) or "none"),
        "time: " + ", ".join(f"{k} {v:.1f} s" for k, v in report["seconds"].items()),
    ]
    if "reference" in report:
        r = report["reference"]
        lines.append(
            f"against {r['reference']} ({r['views']} views): rotation error {r['rotation_error_deg']['mean']:.3f} "
            f"deg mean, {r['rotation_error_deg']['max']:.3f} max; centre error {r['centre_error']['mean']:.2%} "
            f"of the reference's extent mean, {r['centre_error']['max']:.2%} max"
        )
    return lines


@script
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", help="a video, or a folder of photos")
    p.add_argument("out_dir", help="the capture's folder, made (it must not exist, or be empty)")
    p.add_argument("--frames", type=int, help=f"frames kept from a video (default {FRAMES})")
    p.add_argument("--camera_model", default="SIMPLE_RADIAL", choices=tuple(colmap.MODELS), help="the camera")
    p.add_argument("--reference", help="a capture of the same views with known poses: report the errors against it")
    args = p.parse_args(argv)
    if pycolmap is None:
        raise DataError(f"pycolmap is not installed: {INSTALL} (or pip install pycolmap)")
    src, out = args.input, os.path.normpath(args.out_dir)
    if not os.path.exists(src):
        raise DataError(f"{src} not found: give a video or a folder of photos")
    video = os.path.isfile(src)
    if video and src.lower().endswith(HEIC + PHOTOS):
        raise DataError(f"{src} is one photo: give the folder that holds the photos, or a video")
    if args.frames is not None and not video:
        raise DataError("--frames chooses a video's frames: a folder of photos is taken whole")
    frames = FRAMES if args.frames is None else args.frames
    if frames < MIN_VIEWS:
        raise DataError(f"--frames {frames}: a capture needs at least {MIN_VIEWS} views")
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise DataError(f"{out} already exists and is not an empty folder: choose another OUT_DIR or remove it")
    names = None if video else photo_files(src)
    ref = reference_cameras(args.reference) if args.reference else None  # read before the work it would end

    parent = os.path.dirname(out) or "."
    os.makedirs(parent, exist_ok=True)
    work = os.path.join(parent, f".{os.path.basename(out)}.{os.getpid()}.tmp")
    images = os.path.join(work, "images")
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):  # SIGHUP: not on Windows
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), stop)
    try:
        os.makedirs(images)
        start = t = time.perf_counter()
        made = video_frames(src, images, frames) if video else copy_photos(src, names, images)
        stage = time.perf_counter() - t
        total = len(made["frames"])
        model, times, pairs, sizes = reconstruct(work, video or total > EXHAUSTIVE, args.camera_model)
        registered = {model.images[i].name for i in model.reg_image_ids()} if model else set()
        need = max(MIN_VIEWS, math.ceil(total / 2))
        if len(registered) < need:
            raise DataError(
                f"{src}: {len(registered)} of {total} views registered (at least {need} must): the views do not "
                f"overlap, or see too little texture (a blank wall), or turn on the spot: walk around the scene, "
                f"slower, keeping it in view"
            )
        os.makedirs(os.path.join(work, "sparse", "0"))
        model.write(os.path.join(work, "sparse", "0"))
        dropped = [f for f in made["frames"] if f["name"] not in registered]
        for f in dropped:
            os.remove(os.path.join(images, f["name"]))
        for scratch in ("database.db", "pairs.txt", "models"):
            path = os.path.join(work, scratch)
            shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
        camera = next(iter(model.cameras.values()))
        report = {
            "input": dict(made, path=src),
            "registered": {"images": len(registered), "of": total, "fraction": len(registered) / total},
            "mean_reprojection_error_px": model.compute_mean_reprojection_error(),
            "points": model.num_points3D(),
            "camera": f"{camera.model.name} {camera.width}x{camera.height} "
            + " ".join(f"{v:.6g}" for v in camera.params),
            "matching": f"{'sequential' if video or total > EXHAUSTIVE else 'exhaustive'}, {pairs} pairs",
            "models": sizes,
            "dropped": [dict(f, why="not registered") for f in dropped],
            "seconds": {"frames" if video else "photos": stage, **times},
            "pycolmap": f"{pycolmap.__version__}, SIFT on {'CUDA' if pycolmap.has_cuda else 'the CPU'}",
        }
        cams = colmap.cameras(work)  # read as the trainer reads it: a model it refuses is not handed over
        if ref is not None:
            report["reference"] = dict(compare(cams, ref, video), reference=args.reference)
        report["seconds"]["total"] = time.perf_counter() - start
        with open(os.path.join(work, "capture.json"), "w") as f:
            json.dump(report, f, indent=1)
        for root, _, files in os.walk(work):  # all on disk before the rename hands it over
            for path in [root] + [os.path.join(root, name) for name in files]:
                sync(path)
        if os.path.isdir(out):
            os.rmdir(out)  # empty: checked above
        os.rename(work, out)
        sync(parent)
    except Stopped as e:
        print(f"stopped by {signal.Signals(e.args[0]).name}: nothing written to {out}", file=sys.stderr)
        return 128 + e.args[0]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for line in summary(report):
        print(line)
    print(f"report: {os.path.join(out, 'capture.json')}")
    gpu = torch.cuda.is_available()
    print(f"train: python nerf_single.py {'' if gpu else '--preset capture-cpu '}--scene_dir {shlex.quote(out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
