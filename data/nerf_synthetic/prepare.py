"""The NeRF synthetic scenes (lego and the others): download the NeRF example archive, check
it, and extract one scene into data/nerf_synthetic/<scene>.

    python data/nerf_synthetic/prepare.py lego [--data_url URL]

Run from the project root. The archive is the one the original NeRF code's
download_example_data.sh fetches; it stays in data/ for later scenes. An interrupted
download resumes where it stopped when the same command runs again (the bytes so far are
kept in data/<archive>.part). data/README.md says how to get a scene by hand.
"""

import argparse
import http.client
import json
import os
import posixpath
import re
import shutil
import sys
import urllib.error
import urllib.parse
import urllib.request
import zipfile

from tqdm import tqdm

if __package__ in (None, ""):  # run as a script: the project root holds the data package
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from data import DataError, script  # noqa: E402

DATA_URL = "http://cseweb.ucsd.edu/~viscomp/projects/LF/papers/ECCV20/nerf/nerf_example_data.zip"
SPLITS = ("train", "val", "test")
TRIES = 3  # connections per run; an interrupted one resumes where it stopped
MAX_MEMBER = 1 << 30  # bytes a file of the scene may unpack to: lego's largest is under 1 MB


def no_network(url, e):
    return DataError(
        f"cannot reach {urllib.parse.urlparse(url).netloc} ({getattr(e, 'reason', e)}): without a "
        f"network, try the built-in scene (--scene_dir builtin) or get the scene by hand as "
        f"data/README.md explains"
    )


def read_body(response, part, start, total):
    """Append the reply's body to part from byte `start` with a progress bar. Returns the
    bytes part then holds, and whether the body ended cleanly (not cut by an error)."""
    got = start
    with (
        open(part, "ab" if start else "wb") as f,
        tqdm(total=total, initial=start, unit="B", unit_scale=True, desc=os.path.basename(part)) as bar,
    ):
        try:
            while chunk := response.read(1 << 20):
                f.write(chunk)
                bar.update(len(chunk))
                got += len(chunk)
        except (OSError, http.client.HTTPException):
            return got, False  # an interrupted transfer: what arrived is kept
    return got, True


def fetch(url, dest):
    """Download url to dest. Bytes arrive in dest.part; an interrupted download continues
    with a Range request that carries If-Range (the server's ETag or Last-Modified from the
    first reply, kept in dest.part.json), so a file that changed since starts over, and the
    reply's Content-Range must start where the part ends. Only a file known to be whole is
    renamed to dest: as long as the server said, or, where it said no length, ending in a
    zip archive's end record."""
    part, about = dest + ".part", dest + ".part.json"
    got, total = 0, None
    for _ in range(TRIES):
        have = os.path.getsize(part) if os.path.isfile(part) else 0
        validator = json.load(open(about)).get("validator") if have and os.path.isfile(about) else None
        headers = {"Range": f"bytes={have}-", "If-Range": validator} if validator else {}
        try:
            response = urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=60)
        except urllib.error.HTTPError as e:
            whole = re.fullmatch(r"bytes \*/(\d+)", e.headers.get("Content-Range", "")) if e.headers else None
            if e.code == 416 and validator and whole and int(whole[1]) == have:  # nothing left to send
                os.replace(part, dest)
                return dest
            if e.code == 416:  # the part is not a prefix of the file: start over
                os.remove(part)
                continue
            raise DataError(f"{url} answered HTTP {e.code} {e.reason}") from None
        except (urllib.error.URLError, OSError) as e:
            raise no_network(url, e) from None
        with response:
            start, total = 0, None
            if response.status == 206:
                m = re.fullmatch(r"bytes (\d+)-\d+/(\d+|\*)", response.headers.get("Content-Range", "").strip())
                if not m or int(m[1]) != have:
                    tqdm.write(
                        f"the server resumed at {m[1] if m else 'an unknown byte'}, not at byte {have}: starting over"
                    )
                    os.remove(part)
                    continue
                start, total = have, None if m[2] == "*" else int(m[2])
            size = response.headers.get("Content-Length")
            total = total if total is not None else start + int(size) if size else None
            if start == 0:
                os.makedirs(os.path.dirname(dest) or ".", exist_ok=True)
                with open(about, "w") as f:
                    json.dump({"validator": response.headers.get("ETag") or response.headers.get("Last-Modified")}, f)
            got, ended = read_body(response, part, start, total)
        if got == total or total is None and ended and zipfile.is_zipfile(part):
            os.replace(part, dest)
            os.remove(about)
            return dest
        if total is not None and got > total:
            os.remove(part)  # longer than the file: not a part of it
        tqdm.write(
            f"download interrupted at {got} of {total if total is not None else 'an unknown number of'} bytes: resuming"
        )
    raise DataError(
        f"the download of {url} was interrupted {TRIES} times; {part} keeps the "
        f"{got} bytes so far: run the same command again to resume"
    )


def extract_scene(archive, scene, dest):
    """Check that the zip archive holds the scene's three transforms files and every image
    they name, then extract that scene alone into a temporary folder renamed to dest."""
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError) as e:
        os.remove(archive)
        raise DataError(
            f"{archive} is not a zip archive ({e}); it was removed: run the command again to fetch it anew"
        ) from None
    with zf:
        names = set(zf.namelist())
        roots = sorted(
            n[: -len("transforms_train.json")]
            for n in names
            if n.endswith(f"/{scene}/transforms_train.json") or n == f"{scene}/transforms_train.json"
        )
        if not roots:
            held = sorted({n.split("/")[-2] for n in names if n.endswith("/transforms_train.json")})
            raise DataError(f"{archive} holds no scene {scene!r} (it holds: {', '.join(held) or 'none'})")
        prefix = next((r for r in roots if "nerf_synthetic/" in r), roots[0])
        for split in SPLITS:
            name = prefix + f"transforms_{split}.json"
            try:
                frames = json.loads(zf.read(name))["frames"]
                wanted = [posixpath.normpath(prefix + fr["file_path"]) for fr in frames]
            except (KeyError, TypeError, ValueError, zipfile.BadZipFile) as e:
                raise DataError(f"{archive}: {name} is missing or not a transforms file ({type(e).__name__})") from None
            for w in wanted:
                if w not in names and w + ".png" not in names:
                    raise DataError(f"{archive} is incomplete: {name} names {w} but the archive lacks it")
        for info in zf.infolist():
            if info.filename.startswith(prefix) and info.file_size > MAX_MEMBER:
                raise DataError(
                    f"{archive}: {info.filename} would unpack to {info.file_size} bytes, more than "
                    f"the {MAX_MEMBER} a scene's file may have: refused"
                )
        tmp = f"{dest}.tmp{os.getpid()}"
        try:
            for name in sorted(names):
                rel = name[len(prefix) :].split("/")
                if not name.startswith(prefix) or name.endswith("/") or ".." in rel:
                    continue
                os.makedirs(os.path.join(tmp, *rel[:-1]), exist_ok=True)
                with zf.open(name) as src, open(os.path.join(tmp, *rel), "wb") as out:
                    shutil.copyfileobj(src, out)  # reading to the end checks the member's CRC
            os.rename(tmp, dest)
        except zipfile.BadZipFile as e:
            raise DataError(f"{archive} is damaged ({e}): remove it and run the command again") from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return dest


def download(scene="lego", url=DATA_URL, data_dir="data"):
    """Fetch the archive at url once (kept in data_dir for later scenes) and extract the
    scene to data_dir/nerf_synthetic/<scene>. Returns its folder."""
    if not scene or scene != os.path.basename(scene) or scene in (".", ".."):
        raise DataError(f"download needs a scene name such as lego, got {scene!r}")
    address = urllib.parse.urlparse(url)
    if address.scheme not in ("http", "https") or not address.netloc:
        raise DataError(f"--data_url must be an http:// or https:// address, got {url!r}")
    dest = os.path.join(data_dir, "nerf_synthetic", scene)
    if os.path.isdir(dest):
        print(f"{dest} is already there")
        return dest
    archive = os.path.join(data_dir, posixpath.basename(urllib.parse.urlparse(url).path) or "download.zip")
    if not os.path.isfile(archive):
        fetch(url, archive)
    os.makedirs(os.path.dirname(dest), exist_ok=True)
    extract_scene(archive, scene, dest)
    print(f"{scene} is in {dest}: train on it with --scene_dir {dest}")
    return dest


@script
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", nargs="?", default="lego")
    p.add_argument("--data_url", default=DATA_URL, help="the archive to fetch")
    p.add_argument("--data_dir", default="data")
    args = p.parse_args(argv)
    download(args.scene, args.data_url, args.data_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
