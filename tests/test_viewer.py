"""The browser viewer (viewer.py): viser's cameras turned into get_rays', its frames against render_image in every
scene space, the grid left as it was, its share of training's time, and without viser one line; then in a real
headless Chromium (bench.browser: the system's, driven by Playwright), one browser for the module: the page shows
render_image at the camera it reports, starting at the scene's first video camera, a drag through the page brings
a new frame, and a run watched in it goes on when the browser closes."""

import copy
import math
import os
import sys
import threading
import time

import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import tiny_config, user_error
from data import scenes
from data.builtin import prepare as builtin

pytest.importorskip("viser", reason="the viewer's tests need viser: pip install -r requirements-viewer.txt")
import bench  # noqa: E402
import viewer  # noqa: E402

WIDTH, HEIGHT = 600, 64  # the browser's window: the view 340 x 64 beside the docked control panel (docked from 577)


def test_a_viser_camera_sees_each_point_along_get_rays_ray_through_its_pixel():
    """A point in front of an OpenCV camera (x right, y down, +z forward) at pixel (u, v) = K (x/z, y/z) lies on
    the ray get_rays makes through that pixel from c2w_from_viser; viser_from_c2w turns it back."""
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        wxyz, position = (
            torch.nn.functional.normalize(torch.randn(4, generator=gen), dim=0),
            torch.randn(3, generator=gen),
        )
        R = rotation(*wxyz)
        c2w, (W, H, f) = viewer.c2w_from_viser(wxyz, position), (6, 4, 5.0)
        rays_o, rays_d = ns.get_rays(H, W, f, c2w)
        for i, j in [(0, 0), (5, 1), (2, 3)]:
            z = 2.0 + i  # the pixel centre (i + 0.5, j + 0.5) at depth z, in the camera's OpenCV axes
            point = position + R @ torch.tensor([(i + 0.5 - W / 2) / f * z, (j + 0.5 - H / 2) / f * z, z])
            d = (point - rays_o[j, i]) / rays_d[j, i]
            assert torch.allclose(d, d[0].expand(3), atol=1e-4) and d[0] > 0, d
        back, at = viewer.viser_from_c2w(c2w)
        assert np.allclose(abs(np.dot(back, wxyz.numpy())), 1, atol=1e-6) and np.allclose(at, position, atol=1e-6)


def rotation(w, x, y, z):  # the world-from-camera rotation of the unit quaternion (w, x, y, z), as viser's wxyz
    return torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])  # fmt: skip


class Client:  # what the viewer uses of a browser's tab, outside a browser: its id, its scene's background
    client_id = 0

    def __init__(self):
        self.scene, self.images = self, []

    def set_background_image(self, image, **encoding):
        self.images.append(image)


def box_scene(tmp_path):
    return builtin.write_scene(str(tmp_path / "box"), 16, splits={"train": 4, "val": 1, "test": 3})


def frame(scene_dir, tmp_path, sampler="uniform"):
    """An untrained model of the scene in its space, viewed at its first video camera through a canvas of 96 x 64
    capped at 48 px: the viewer, its full-size frame (rendered in bands of rows), the Camera and c2w it shows, and
    render_image's there (uint8), the training views and the grid (or None), and the grid's state before."""
    cfg = scenes.resolve(tiny_config(scene_dir, tmp_path, sampler=sampler, occ_res=16, testskip=0))[0]
    views, model, grid = scenes.load_views(cfg, "train"), ns.make_model(cfg), ns.make_grid(cfg, "cpu")
    if grid is not None:
        grid.occupied[::3] = False  # a grid that has learnt something
    before = None if grid is None else copy.deepcopy(grid.state_dict())
    v = ns.open_viewer(model, views, cfg, None, grid, "127.0.0.1", 0)
    v.cap.value = 48
    wxyz, position = viewer.viser_from_c2w(scenes.video_path(cfg, 4)[0])
    watch = v.watches[0] = viewer.Watch(Client(), (tuple(wxyz), tuple(position), 0.8, 96, 64), 1)
    image, (camera, c2w) = v.render(watch, 1, watch.camera, True), sent(v, watch)
    rgb, depth, acc = ns.render_image(model, camera, c2w, cfg, None, grid)
    v.mode.value = "depth"
    depths = (
        v.render(watch, 1, watch.camera, True),
        ns.to_uint8(scenes.depth_map(depth, acc, cfg.scene_space, cfg.near, cfg.far)),
    )
    v.mode.value = "colour"
    return dict(
        viewer=v, image=image, camera=camera, rgb=ns.to_uint8(rgb), depths=depths, views=views, grid=grid, before=before
    )


def sent(v, watch):
    """The Camera and c2w of the full-size frame of the watch's camera."""
    wxyz, position, fov, *canvas = watch.camera
    return viewer.view_of(fov, *v.size(watch.camera, True), v.ndc), viewer.c2w_from_viser(wxyz, position)


@pytest.mark.parametrize("space", ["box", "ndc", "contract"])
def test_a_frame_is_render_image_at_the_viewers_camera_in_every_scene_space(tmp_path, space):
    """NDC's cameras are in the world, its rays through NDC (render_image's scene_rays)."""
    writers = {"ndc": builtin.write_forward_scene, "contract": builtin.write_around_scene}
    scene = box_scene(tmp_path) if space == "box" else writers[space](str(tmp_path / space), 16, n_views=9)
    f = frame(scene, tmp_path)
    with f["viewer"] as v:
        assert (f["camera"].width, f["camera"].height) == (48, 32) and f["image"].shape == (32, 48, 3)
        assert np.abs(f["image"].astype(int) - f["rgb"]).max() <= 1, "the bands of rows are the image"
        assert np.abs(f["depths"][0].astype(int) - f["depths"][1]).max() <= 1, "depth as render draws it"
        assert len(v.frustums) == len(f["views"].poses)


def test_rendering_leaves_the_grid_as_it_was(tmp_path):
    f = frame(box_scene(tmp_path), tmp_path, sampler="occupancy")
    with f["viewer"]:
        assert np.abs(f["image"].astype(int) - f["rgb"]).max() <= 1
        after = f["grid"].state_dict()
        assert all(torch.equal(t, after[k]) if torch.is_tensor(t) else t == after[k] for k, t in f["before"].items())


def test_during_training_the_viewer_takes_its_share_of_the_time_and_none_unwatched(tmp_path, capsys):
    """Steps of 10 ms: with no browser the viewer renders nothing; with one watching, each frame starts once the
    frames before it took at most SHARE of the time since the first; an error in it closes it, in one line, and
    training goes on."""
    with frame(box_scene(tmp_path), tmp_path)["viewer"] as v:
        v.watches.clear()
        for it in range(20):
            v.between_steps(it)
        assert v.frames == 0
        v.watches[0] = viewer.Watch(Client(), ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, -4.0), 0.8, 64, 64), 1)
        v.cap.value, spans, step = 16, [], v.step

        def timed():
            t0 = time.perf_counter()
            spans.append((t0, step(), time.perf_counter() - t0))

        v.step = timed
        for it in range(10**6):
            time.sleep(0.01)
            v.between_steps(it)  # at rest, a frame of each new iteration where the share allows
            if len(spans) == 4:
                break
        assert all(rendered for _, rendered, _ in spans) and v.frames == 4
        for k in range(1, 4):
            assert sum(took for *_, took in spans[:k]) <= viewer.SHARE * (spans[k][0] - spans[0][0]) + 1e-3
        v.picture = lambda *a: 1 / 0
        v.next_at = 0.0
        v.between_steps(-1)  # the view is out of date: it renders, and fails
        assert v.closed
    assert "viewer closed by ZeroDivisionError" in capsys.readouterr().out


def test_a_newer_camera_abandons_a_render(tmp_path, monkeypatch):
    monkeypatch.setattr(viewer, "BAND_RAYS", 1)  # a band a row
    with frame(box_scene(tmp_path), tmp_path)["viewer"] as v:
        watch, picture, bands = v.watches[0], v.picture, []

        def moved_on(*args):
            bands.append(picture(*args))
            watch.version += 1  # the browser sent a newer camera
            return bands[-1]

        v.picture = moved_on
        assert v.render(watch, watch.version, watch.camera, True) is None and len(bands) == 1


def test_without_viser_view_says_how_to_install_it_and_training_works(trained, monkeypatch, capsys):
    user, cfg = trained
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser fails, as where it is not installed
    monkeypatch.delitem(sys.modules, "viewer")
    ckpt = str(user / "ckpts" / "run" / "latest.pt")
    user_error(capsys, ["view", "--checkpoint", ckpt], ["pip install -r requirements-viewer.txt"])
    user_error(capsys, ["train", "--resume", ckpt, "--n_iters", "3", "--view"], ["requirements-viewer.txt"])
    user_error(capsys, ["train", "--resume", ckpt, "--port", "8081"], ["add --view"])
    assert ns.main(["train", "--resume", ckpt, "--n_iters", "3"]) == 0


# ----------------------------------------------------------------------------- in a headless Chromium
@pytest.fixture(scope="module")
def chromium():
    pytest.importorskip(
        "playwright", reason="the browser tests need playwright: pip install -r requirements-viewer.txt"
    )
    if not os.path.exists(bench.CHROMIUM):
        pytest.skip(f"no Chromium at {bench.CHROMIUM}: apt-get install chromium")
    with bench.browser() as b:
        yield b


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return builtin.write_scene(str(tmp_path_factory.mktemp("viewed")), 16, splits={"train": 8, "val": 1, "test": 3})


@pytest.fixture(scope="module")
def viewing(scene, chromium, tmp_path_factory):
    """`view` of a run trained 40 iterations, served in a thread, and its page in the browser."""
    out = tmp_path_factory.mktemp("runs")
    ns.train(tiny_config(scene, out, n_iters=40, i_save=40, lr=5e-3, testskip=0))
    r = ns.restore(str(out / "run" / "latest.pt"))
    v = ns.open_viewer(r.model, scenes.load_views(r.cfg, "train"), r.cfg, r.dtype, r.grid, "127.0.0.1", 0)
    v.cap.value = 2048  # a frame at the canvas's own size: the page shows it a pixel a pixel
    v.cams.value = False  # nothing drawn over it
    serving = threading.Thread(target=v.serve)
    serving.start()
    page = bench.open_page(chromium, f"http://127.0.0.1:{v.server.get_port()}", WIDTH, HEIGHT)
    yield v, page, r
    v.close()
    serving.join()


def full_frame(v, after=0, timeout=60):
    """The only browser's Watch once a frame at full size of a camera newer than version `after` was sent."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        watch = next(iter(v.watches.values()), None)
        if watch and watch.shown[1] and watch.shown[0] > after:
            return watch
        time.sleep(0.02)
    raise TimeoutError("no full-size frame")


def shown(page):
    """The view, once two screenshots agree (the frame sent is decoded and drawn)."""
    last = bench.view_region(page)
    for _ in range(50):
        time.sleep(0.1)
        now = bench.view_region(page)
        if np.array_equal(now, last):
            return now
        last = now
    raise TimeoutError("the view keeps changing")


def psnr_to_render(picture, v, watch, r):
    camera, c2w = sent(v, watch)
    rgb = ns.render_image(r.model, camera, c2w, r.cfg, r.dtype, r.grid)[0]
    assert picture.shape == (camera.height, camera.width, 3), (picture.shape, camera)
    return ns.psnr(torch.from_numpy(picture) / 255.0, rgb)


def test_the_page_shows_render_image_at_its_camera_starting_at_the_first_video_camera(viewing):
    v, page, r = viewing
    watch = full_frame(v)
    first, c2w = scenes.video_path(r.cfg, ns.RENDER_FRAMES)[0], sent(v, watch)[1]
    assert torch.allclose(c2w[:3, 3], first[:3, 3], atol=1e-4) and torch.allclose(c2w[:3, 2], first[:3, 2], atol=1e-3)
    cam = scenes.load_views(r.cfg, "train").camera  # and the training cameras' field of view
    assert math.isclose(watch.camera[2], 2 * math.atan(cam.height / 2 / float(cam.focal[0][1])), rel_tol=1e-6)
    assert psnr_to_render(shown(page), v, watch, r) >= 30.0


def test_the_play_button_moves_the_camera_along_the_render_path_and_stops(viewing):
    v, page, r = viewing
    path = scenes.video_path(r.cfg, ns.RENDER_FRAMES)[:, :3, 3].double()
    start = full_frame(v).camera[1]
    page.get_by_role("button", name="Play the render path").click()
    t0 = time.perf_counter()
    while (at := torch.tensor(next(iter(v.watches.values())).camera[1])).allclose(torch.tensor(start)):
        assert time.perf_counter() - t0 < 30, "the camera did not move"
        time.sleep(0.02)
    assert (path - at).norm(dim=-1).min() < 1e-4  # on the path
    page.get_by_role("button", name="Stop").click()
    while v.play_from is not None:
        time.sleep(0.02)


def test_a_drag_in_the_page_brings_a_new_frame(viewing):
    v, page, r = viewing
    before, version = shown(page), full_frame(v).shown[0]
    bench.drag(page, 80, 0.5)
    watch = full_frame(v, after=version)
    after = shown(page)
    assert not np.array_equal(before, after)
    assert psnr_to_render(after, v, watch, r) >= 30.0


def test_a_run_watched_in_the_browser_goes_on_when_the_browser_closes(scene, chromium, tmp_path, monkeypatch, recwarn):
    """train --view: the browser sees frames of the run, the browser closes, and the run trains on to its end. viser
    tells the viewer of the closing late here, after a frame went to the closed connection: it is dropped silently."""
    seen, watched, closed, told = [], threading.Event(), threading.Event(), []
    between_steps, disconnect = viewer.Viewer.between_steps, viewer.Viewer.disconnect

    def step_and_wait(self, it):  # hold training at iteration 10 until the page shows a frame, at 20 until it closed
        seen.append((it, self))
        between_steps(self, it)
        while it == 10 and not watched.is_set() or it == 20 and not (closed.is_set() and told):
            time.sleep(0.01)
            between_steps(self, it)
        if it == 20:  # closed, and viser has called disconnect: a frame to the closed browser, then the news
            frames = self.frames
            self.refresh()
            while self.frames == frames and not self.closed:
                time.sleep(0.01)
                between_steps(self, it)
            disconnect(self, told[0])

    monkeypatch.setattr(viewer.Viewer, "between_steps", step_and_wait)
    monkeypatch.setattr(viewer.Viewer, "disconnect", lambda self, client: told.append(client))
    cfg = tiny_config(scene, tmp_path, n_iters=30, i_save=30, testskip=0)
    urls = []
    monkeypatch.setattr(ns.runtime, "log", lambda text: urls.append(text.split()[1]) if text[:7] == "viewer:" else 0)
    training = threading.Thread(target=ns.train, args=(cfg, None, ("127.0.0.1", 0)))
    training.start()
    while not urls:
        time.sleep(0.01)
    page = bench.open_page(chromium, urls[0], WIDTH, HEIGHT)
    while not (seen and seen[-1][1].frames):  # a frame sent
        time.sleep(0.02)
    shown(page)  # and drawn
    watched.set()
    chromium.close()
    closed.set()
    training.join(timeout=60)
    assert not training.is_alive()
    assert torch.load(tmp_path / "run" / "latest.pt", weights_only=True)["iter"] == 30
    v = seen[-1][1]
    assert [it for it, _ in seen] == list(range(1, 31)) and v.frames >= 2 and v.closed  # closed at the end
    assert not v.watches and not [w for w in recwarn if "closed connection" in str(w.message)]
