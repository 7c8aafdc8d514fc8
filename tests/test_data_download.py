"""data/nerf_synthetic/prepare.py: against a local HTTP server serving a small archive built
here. The transfer is cut part-way and resumed with a Range request; the scene is verified,
extracted alone and atomically, and trains."""

import io
import os
import socket
import threading
import zipfile
import zlib
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import torch

import nerf_single as ns
from conftest import load_blender, tiny_config, write_scene
from data.nerf_synthetic import prepare

TRIES = prepare.TRIES


class Archive(BaseHTTPRequestHandler):
    """Serves server.data at any path with an ETag of its content, honouring `Range: bytes=N-`
    (when server.ranges) under `If-Range` as RFC 9110 says: the whole file with 200 when the
    validator does not match. The first server.drops connections are cut after server.cut
    bytes of body; server.skew shifts the start a 206 reply announces and sends;
    server.length False leaves out Content-Length; every reply ends server.short bytes early."""

    def do_GET(self):
        s = self.server
        s.requests.append(self.headers.get("Range"))
        etag = f'"{zlib.crc32(s.data):08x}"'
        ranged = s.ranges and self.headers.get("Range") and self.headers.get("If-Range") == etag
        start = int(self.headers["Range"][len("bytes=") : -1]) + s.skew if ranged else 0
        if start >= len(s.data):
            self.send_response(416)
            self.send_header("Content-Range", f"bytes */{len(s.data)}")
            self.end_headers()
            return
        body = s.data[start:]
        self.send_response(206 if ranged else 200)
        self.send_header("ETag", etag)
        if ranged:
            self.send_header("Content-Range", f"bytes {start}-{len(s.data) - 1}/{len(s.data)}")
        if s.length:
            self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if s.drops > 0:
            s.drops -= 1
            body = body[: s.cut]
        self.wfile.write(body[: max(0, len(body) - s.short)])
        self.close_connection = True

    def log_message(self, *args):
        pass


@pytest.fixture
def server(monkeypatch):
    for k in ("http_proxy", "HTTP_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(k, raising=False)
    s = ThreadingHTTPServer(("127.0.0.1", 0), Archive)
    s.data, s.requests, s.ranges, s.drops, s.cut, s.skew, s.length, s.short = b"", [], True, 0, 0, 0, True, 0
    s.url = f"http://127.0.0.1:{s.server_address[1]}/nerf_example_data.zip"
    t = threading.Thread(target=s.serve_forever, args=(0.01,), daemon=True)  # polled: shutdown waits one interval
    t.start()
    yield s
    s.shutdown()
    s.server_close()


def make_archive(tmp_path, drop=None, seed=0):
    """A zip laid out like the NeRF example data: nerf_synthetic/lego beside another scene."""
    src = tmp_path / "src"
    write_scene(src / "nerf_synthetic" / "lego", n=3, seed=seed)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for d, _, files in os.walk(src):
            for f in files:
                p = os.path.join(d, f)
                rel = os.path.relpath(p, src).replace(os.sep, "/")
                if rel != drop:
                    zf.write(p, rel)
        zf.writestr("nerf_llff_data/fern/poses_bounds.npy", b"\0" * 100)
    return buf.getvalue(), src / "nerf_synthetic" / "lego"


def tree(root):
    return {
        os.path.relpath(os.path.join(d, f), root): open(os.path.join(d, f), "rb").read()
        for d, _, files in os.walk(root)
        for f in files
    }


def download(capsys, url):
    """Exit code and the error lines (stderr also carries the progress bar)."""
    rc = prepare.main(["lego", "--data_url", url])
    lines = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in lines if "error" in line]
    assert errors == lines[-1:] or not errors, lines  # an error is the last line, alone
    return rc, errors


@pytest.mark.parametrize("ranges", [True, False])
def test_download_resumes_verifies_extracts_the_scene_alone_and_it_trains(
    tmp_path, monkeypatch, capsys, server, ranges
):
    server.data, lego = make_archive(tmp_path)
    server.ranges, server.drops, server.cut = ranges, 1, len(server.data) // 3
    monkeypatch.chdir(tmp_path)
    rc, err = download(capsys, server.url)
    assert rc == 0, err
    # the second connection asked for the rest; a server that ignores Range sends it all again
    assert server.requests == [None, f"bytes={len(server.data) // 3}-"]
    assert open("data/nerf_example_data.zip", "rb").read() == server.data
    assert tree("data/nerf_synthetic/lego") == tree(lego)
    assert sorted(os.listdir("data")) == ["nerf_example_data.zip", "nerf_synthetic"]
    assert os.listdir("data/nerf_synthetic") == ["lego"]  # no fern, no temporary folder
    cfg = tiny_config("data/nerf_synthetic/lego", tmp_path / "runs", n_iters=6, i_save=6)
    run = ns.train(cfg)
    ckpt = torch.load(os.path.join(run, "latest.pt"), weights_only=True)
    assert ckpt["iter"] == 6
    torch.testing.assert_close(
        load_blender("data/nerf_synthetic/lego", "train", 8).images, load_blender(str(lego), "train", 8).images
    )
    # again: the scene is there, nothing is fetched
    rc, _ = download(capsys, server.url)
    assert rc == 0 and len(server.requests) == 2


def test_download_cut_every_time_keeps_the_part_and_resumes_on_the_next_run(tmp_path, monkeypatch, capsys, server):
    server.data, lego = make_archive(tmp_path)
    server.drops, server.cut = TRIES, 1000
    monkeypatch.chdir(tmp_path)
    rc, err = download(capsys, server.url)
    assert rc == 2 and len(err) == 1 and "run the same command again to resume" in err[0], err
    assert "data/nerf_example_data.zip.part" in err[0]
    assert os.path.getsize("data/nerf_example_data.zip.part") == 1000 * TRIES
    assert not os.path.exists("data/nerf_synthetic/lego") and not os.path.exists("data/nerf_example_data.zip")
    rc, err = download(capsys, server.url)
    assert rc == 0, err
    assert server.requests[TRIES] == f"bytes={1000 * TRIES}-"
    assert open("data/nerf_example_data.zip", "rb").read() == server.data
    assert tree("data/nerf_synthetic/lego") == tree(lego)


@pytest.mark.parametrize(
    "archive, words",
    [
        ("not a zip", ["not a zip archive", "removed"]),
        ("lacks an image", ["incomplete", "nerf_synthetic/lego/test/r_1"]),
        ("lacks a split", ["transforms_val.json"]),
        ("no lego", ["no scene 'lego'", "fern"]),
        ("damaged", ["damaged", "Bad CRC"]),  # found while extracting: after other files were written
    ],
)
def test_a_bad_archive_is_a_clear_error_and_leaves_no_scene(tmp_path, monkeypatch, capsys, server, archive, words):
    if archive == "not a zip":
        server.data = b"<html>moved</html>" * 10
    elif archive == "no lego":
        src = tmp_path / "fern"
        write_scene(src, n=1)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            zf.write(src / "transforms_train.json", "nerf_synthetic/fern/transforms_train.json")
        server.data = buf.getvalue()
    elif archive == "damaged":
        server.data, lego = make_archive(tmp_path)
        last = open(lego / "val" / "r_2.png", "rb").read()  # the last file extracted
        at = server.data.index(last) + len(last) // 2
        server.data = server.data[:at] + bytes([server.data[at] ^ 0xFF]) + server.data[at + 1 :]
    else:
        drop = {
            "lacks an image": "nerf_synthetic/lego/test/r_1.png",
            "lacks a split": "nerf_synthetic/lego/transforms_val.json",
        }[archive]
        server.data, _ = make_archive(tmp_path, drop)
    monkeypatch.chdir(tmp_path)
    rc, err = download(capsys, server.url)
    assert rc == 2 and len(err) == 1, err
    for w in words:
        assert w in err[0], err[0]
    assert os.listdir("data/nerf_synthetic") == []  # no scene, whole or half, no temporary folder
    assert os.path.exists("data/nerf_example_data.zip") == (archive != "not a zip")


def test_no_network_says_so_in_one_sentence(tmp_path, monkeypatch, capsys):
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    monkeypatch.chdir(tmp_path)
    rc, err = download(capsys, f"http://127.0.0.1:{port}/nerf_example_data.zip")
    assert rc == 2 and len(err) == 1, err
    assert f"cannot reach 127.0.0.1:{port}" in err[0]
    assert "--scene_dir builtin" in err[0] and "data/README.md" in err[0]
    assert not os.path.exists("data")


@pytest.mark.parametrize("scene", ["../lego", "", ".."])
def test_a_scene_name_that_is_a_path_is_refused(tmp_path, monkeypatch, scene):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(prepare.DataError, match="scene name"):
        prepare.download(scene, "http://127.0.0.1:9/x.zip")
    assert not os.path.exists("data")


def test_a_resume_at_the_wrong_offset_starts_over(tmp_path, monkeypatch, capsys, server):
    """The server answers the Range request from another byte than asked (its
    Content-Range says so): appending that would splice the file, so it starts over."""
    server.data, lego = make_archive(tmp_path)
    server.drops, server.cut, server.skew = 1, 5000, 7
    monkeypatch.chdir(tmp_path)
    rc, err = download(capsys, server.url)
    assert rc == 0, err
    assert server.requests == [None, "bytes=5000-", None]
    assert open("data/nerf_example_data.zip", "rb").read() == server.data
    assert tree("data/nerf_synthetic/lego") == tree(lego)


def test_a_file_that_changed_between_tries_is_fetched_anew_not_spliced(tmp_path, monkeypatch, capsys, server):
    old, _ = make_archive(tmp_path / "old")
    new, lego = make_archive(tmp_path / "new", seed=1)
    assert old != new
    server.data, server.drops, server.cut = old, TRIES, 1000
    monkeypatch.chdir(tmp_path)
    rc, _ = download(capsys, server.url)  # cut every time: the part holds old bytes
    assert rc == 2 and os.path.getsize("data/nerf_example_data.zip.part") == 1000 * TRIES
    server.data = new  # the file changes on the server
    rc, err = download(capsys, server.url)
    assert rc == 0, err
    assert server.requests[-1] == f"bytes={1000 * TRIES}-"  # asked to resume, under If-Range ...
    assert open("data/nerf_example_data.zip", "rb").read() == new  # ... and got the new file whole
    assert tree("data/nerf_synthetic/lego") == tree(lego)


@pytest.mark.parametrize("case", ["short body", "no Content-Length"])
def test_a_body_that_ends_early_is_kept_as_part_never_renamed(tmp_path, monkeypatch, capsys, server, case):
    server.data, _ = make_archive(tmp_path)
    server.short = 100  # every reply ends 100 bytes before its end ...
    server.length = case == "short body"  # ... which Content-Length says, or nothing does
    monkeypatch.chdir(tmp_path)
    rc, err = download(capsys, server.url)
    assert rc == 2 and "run the same command again to resume" in err[0], err
    assert os.path.exists("data/nerf_example_data.zip.part")
    assert not os.path.exists("data/nerf_example_data.zip") and not os.path.exists("data/nerf_synthetic/lego")


@pytest.mark.parametrize("url", ["notaurl", "ftp://host/x.zip", "http:///x.zip"])
def test_a_malformed_data_url_is_exit_2(tmp_path, monkeypatch, capsys, url):
    monkeypatch.chdir(tmp_path)
    rc, err = download(capsys, url)
    assert rc == 2 and len(err) == 1 and "--data_url" in err[0] and repr(url) in err[0], err
    assert not os.path.exists("data")


def test_a_member_above_the_size_limit_is_refused(tmp_path, monkeypatch, capsys, server):
    server.data, _ = make_archive(tmp_path)
    monkeypatch.setattr(prepare, "MAX_MEMBER", 500)  # the scene's PNGs are larger than this
    monkeypatch.chdir(tmp_path)
    rc, err = download(capsys, server.url)
    assert rc == 2 and "would unpack to" in err[0] and "refused" in err[0], err
    assert os.listdir("data/nerf_synthetic") == []
