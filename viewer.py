"""A live view of a radiance field in the browser, through viser (requirements-viewer.txt): the scene's training
cameras as frustums, and the field rendered from wherever the browser's camera is, small while it moves and at
full size once it rests. nerf_single.py opens it for `view --checkpoint RUN/latest.pt`, and for `train --view`
between training steps; `picture` is all it knows of NeRF: a function that renders a view through render_image.

Cameras: viser's are OpenCV's (x right, y down, +z forward), nerf_single's OpenGL's (y up, looking down -z);
c2w_from_viser and viser_from_c2w turn one into the other."""

import contextlib
import io
import math
import threading
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import viser
from viser import transforms

import runtime
from data import llff
from data.scenes import Camera

PREVIEW_S = 0.1  # while the camera moves, a frame takes about this long at the rays/s measured on the last frames
REST_S = 0.25  # the camera rests once it has not moved for this long: its view is rendered at full size
FIRST_RAYS = 4096  # the first frame's size, before any rays/s is measured
BAND_RAYS = 8192  # a frame is rendered in bands of rows of about this many rays: a newer camera abandons it between
SHARE = 0.08  # during training the viewer takes at most this share of the time (a step takes the rest)
PATH_FPS = 30  # the render path plays at the speed of render's videos
GL_FROM_CV = np.diag([1.0, -1.0, -1.0])  # OpenCV's camera axes to OpenGL's: y and z turn round


def c2w_from_viser(wxyz, position):
    """The camera-to-world [4, 4] (float32, OpenGL's axes, as get_rays takes it) of a viser camera: its rotation wxyz
    and position, OpenCV's axes."""
    c2w = np.eye(4)
    c2w[:3, :3] = transforms.SO3(np.asarray(wxyz, np.float64)).as_matrix() @ GL_FROM_CV
    c2w[:3, 3] = position
    return torch.tensor(c2w, dtype=torch.float32)


def viser_from_c2w(c2w):
    """(wxyz, position) of the viser camera at the camera-to-world c2w [4, 4] (OpenGL's axes)."""
    c2w = np.asarray(c2w, np.float64)
    return transforms.SO3.from_matrix(c2w[:3, :3] @ GL_FROM_CV).wxyz, c2w[:3, 3]


def view_of(fov, width, height, ndc):
    """The pinhole Camera of a browser's view: width x height pixels seeing `fov` (radians) from top to bottom of a
    canvas whose shape they have (the browser stretches the image over it); ndc: the scene's NDC projection, if any."""
    fy = height / 2 / math.tan(fov / 2)
    return Camera(height, width, torch.tensor([fy, fy]), torch.tensor([width / 2, height / 2]), None, ndc)


@dataclass
class Watch:
    """One browser tab: the newest camera it sent (wxyz, position, fov, canvas width and height; version counts the
    changes), when it last moved, and the frame last sent: its version, whether at full size, the training iteration
    it showed."""

    client: viser.ClientHandle
    camera: tuple = None
    version: int = 0
    moved: float = 0.0
    shown: tuple = (-1, False, -1)


class Viewer:
    """A viser server on host:port showing `views` (nerf_single's Views: poses, camera, images) as frustums, starting
    each browser at the first camera of `path` (the render path [N, 4, 4], played by a button); it renders with
    picture(camera, c2w, depth) -> uint8 [H, W, 3], colour or the depth map."""

    def __init__(self, views, path, picture, host="127.0.0.1", port=8080):
        self.path, self.picture, self.ndc = path.cpu().numpy(), picture, views.camera.ndc
        self.watches, self.lock, self.rays_s, self.frames = {}, threading.Lock(), None, 0
        self.play_from, self.played, self.next_at, self.it, self.closed = None, -1, 0.0, 0, False
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: the one line below says where it is
            self.server = server = viser.ViserServer(host=host, port=port, verbose=False)
        server.gui.main_panel.dock_right()  # beside the view, not over it
        server.gui.configure_theme(control_width="small", show_logo=False, show_share_button=False)
        self.mode = server.gui.add_dropdown("Show", ("colour", "depth"), initial_value="colour")
        largest = max(int(views.camera.width), int(views.camera.height))  # the training images' detail, by default
        self.cap = server.gui.add_slider("Max size (px)", 8, 2048, 1, largest)
        self.play = server.gui.add_button("Play the render path")
        self.cams = server.gui.add_checkbox("Training cameras", True)
        for handle in (self.mode, self.cap):
            handle.on_update(lambda _: self.refresh())
        self.play.on_click(lambda _: self.toggle_play())
        self.frustums = self.add_frustums(views)
        self.cams.on_update(lambda _: self.show_cameras())
        # the path's first camera, orbiting the point its cameras look at, upright as they are on average
        centre, up = llff.axes_centre(self.path)[0], self.path[:, :3, 1].mean(0)
        server.scene.set_up_direction(up := up / np.linalg.norm(up))
        start = server.initial_camera
        start.fov = float(2 * math.atan(views.camera.height / 2 / float(views.camera.focal[0][1])))
        start.position, start.look_at, start.up = self.path[0, :3, 3], centre, up
        server.on_client_connect(self.connect)
        server.on_client_disconnect(self.disconnect)
        runtime.log(f"viewer: http://{server.get_host()}:{server.get_port()}")

    def add_frustums(self, views):
        """The training cameras, wireframes a twentieth of their distance to the path's centre deep."""
        cam, poses = views.camera, views.poses.cpu().numpy()
        depth = 0.05 * float(np.median(np.linalg.norm(poses[:, :3, 3] - llff.axes_centre(self.path)[0], axis=-1)))
        frustums = []
        for k, pose in enumerate(poses):
            wxyz, position = viser_from_c2w(pose)
            fov = 2 * math.atan(cam.height / 2 / float(cam.focal[k][1]))
            frustums.append(self.server.scene.add_camera_frustum(
                f"/training/{k}", fov, cam.width / cam.height, scale=depth, thickness=1.5, thickness_units="screen",
                wxyz=wxyz, position=position,
            ))  # fmt: skip
        return frustums

    # ------------------------------------------------------------------------- what the browsers send
    def connect(self, client):
        with self.lock:
            watch = self.watches[client.client_id] = Watch(client)

        @client.camera.on_update
        def moved(camera):
            seen = (tuple(camera.wxyz), tuple(camera.position), camera.fov, camera.image_width, camera.image_height)
            with self.lock:
                if seen != watch.camera:
                    watch.camera, watch.version, watch.moved = seen, watch.version + 1, time.perf_counter()

    def disconnect(self, client):
        with self.lock:
            self.watches.pop(client.client_id, None)

    def show_cameras(self):
        for frustum in self.frustums:
            frustum.visible = self.cams.value

    def refresh(self):  # the settings changed: every view again at full size
        with self.lock:
            for watch in self.watches.values():
                watch.shown = (-1, False, -1)

    def toggle_play(self):
        self.play_from = None if self.play_from is not None else time.perf_counter()
        self.play.label = "Stop" if self.play_from is not None else "Play the render path"

    # ------------------------------------------------------------------------- rendering
    def next_frame(self, now):
        """The first browser whose view is out of date, the camera and whether at full size (None: none is)."""
        with self.lock:
            for watch in self.watches.values():
                full = now - watch.moved >= REST_S and self.play_from is None
                version, was_full, it = watch.shown
                if watch.camera and (version != watch.version or full and (not was_full or it != self.it)):
                    return watch, watch.version, watch.camera, full
        return None

    def size(self, camera, full):
        """The frame's width and height: the canvas's shape, within the size cap, and while the camera moves about
        PREVIEW_S of rendering at the measured rays/s."""
        *_, width, height = camera
        scale = min(1.0, self.cap.value / max(width, height))
        if not full:
            scale = min(scale, math.sqrt((self.rays_s * PREVIEW_S if self.rays_s else FIRST_RAYS) / (width * height)))
        return max(1, round(width * scale)), max(1, round(height * scale))

    def render(self, watch, version, camera, full):
        """The frame (uint8), in bands of rows; None where the browser's camera moved on before its last band."""
        width, height = self.size(camera, full)
        view, c2w = view_of(camera[2], width, height, self.ndc), c2w_from_viser(*camera[:2])
        rows, bands, t0 = max(1, BAND_RAYS // width), [], time.perf_counter()
        for top in range(0, height, rows):
            if watch.version != version or watch.client.client_id not in self.watches:
                return None
            band = view._replace(height=min(rows, height - top), center=view.center - torch.tensor([0.0, top]))
            bands.append(self.picture(band, c2w, self.mode.value == "depth"))
        rays_s = width * height / max(time.perf_counter() - t0, 1e-6)
        self.rays_s = rays_s if self.rays_s is None else 0.5 * (self.rays_s + rays_s)
        return np.concatenate(bands)

    def step(self):
        """Move the browsers' cameras along the path while it plays, and render one out-of-date view; whether there
        was one."""
        now = time.perf_counter()
        if self.play_from is not None and self.played != (k := int((now - self.play_from) * PATH_FPS) % len(self.path)):
            wxyz, position, self.played = *viser_from_c2w(self.path[k]), k
            for watch in list(self.watches.values()):
                with watch.client.atomic():
                    watch.client.camera.wxyz, watch.client.camera.position = wxyz, position
        job = self.next_frame(now)
        if job is None:
            return False
        (watch, version, _, full), image = job, self.render(*job)
        if image is not None and watch.client.client_id in self.watches:  # not a browser that closed meanwhile
            with warnings.catch_warnings():  # nor one that closed before viser told us: its frame is dropped, rightly
                warnings.filterwarnings("ignore", "Queued a BackgroundImageMessage on a closed connection")
                watch.client.scene.set_background_image(image, format="jpeg", jpeg_quality=90)
            watch.shown, self.frames = (version, full, self.it), self.frames + 1
        return True

    def serve(self):
        """Render for the browsers until Ctrl-C."""
        try:
            while not self.closed:
                if not self.step():
                    time.sleep(0.01)
        except KeyboardInterrupt:
            pass  # how a viewer is closed
        finally:
            self.close()

    def between_steps(self, it):
        """During training, after iteration `it`: a frame, where a browser watches and the viewer has taken less than
        SHARE of the time; an error of the viewer's closes it, and training goes on."""
        if self.closed or not self.watches or time.perf_counter() < self.next_at:
            return
        self.it, t0 = it, time.perf_counter()
        try:
            self.step()
        except Exception as e:
            runtime.log(f"viewer closed by {type(e).__name__}: {runtime.first_line(e)}; training goes on")
            self.close()
            return
        took = time.perf_counter() - t0
        self.next_at = t0 + took / SHARE

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if not self.closed:
            self.closed = True
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
