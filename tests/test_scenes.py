"""The program on each kind of scene it reads: what it decides from a scene's cameras (NDC for
forward-facing captures, all of space contracted or a box for those that walk around), and short runs on the built-in
forward-facing scene and on a real capture, whose bad input is one error line."""

import dataclasses
import json
import os
import shutil

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import JUICEBOX, cli_flags, needs_juicebox, tiny_config, user_error
from data import DataError, colmap, llff, scenes
from data.builtin import prepare as builtin


@pytest.fixture(scope="module")
def forward(tmp_path_factory):
    """The built-in forward-facing scene in the LLFF layout, 32 px wide, and a run of 200 iterations on it."""
    root = tmp_path_factory.mktemp("forward")
    scene = builtin.write_forward_scene(str(root / "scene"), 32)
    cfg = tiny_config(scene, root / "out", res=32, W=32, N_coarse=16, N_fine=16, batch_rays=256, lr=3e-3,
                      n_iters=200, warmup_iters=20, i_save=200, i_print=100, testskip=0, i_video=0)  # fmt: skip
    ns.train(cfg)
    return scene, str(root / "out" / "run" / "latest.pt")


def test_a_forward_facing_capture_takes_ndc_and_one_that_walks_around_a_box(forward):
    scene, _ = forward
    cfg, says = scenes.resolve(ns.Config(scene_dir=scene))
    assert (cfg.scene_space, cfg.near, cfg.far, cfg.bound, cfg.white_bkgd, cfg.testskip) == ("ndc", 0, 1, 1, False, 1)
    assert cfg.factor == 2  # the smallest images there are: the 16-px images_2/
    assert scenes.resolve(ns.Config(scene_dir=scene, res=32))[0].factor == 1  # 32 px: images/, not upsampled
    assert says == "llff capture, views within 10 degrees of their mean: forward-facing, in NDC"
    boxed, says = scenes.resolve(ns.Config(scene_dir=scene, scene_space="box"))
    cams = llff.cameras(scene, boxed.factor, spherical=True)
    assert boxed.scene_space == "box" and boxed.near == pytest.approx(0.9 * cams["bounds"].min())
    assert boxed.far > 2 * np.linalg.norm(cams["poses"][:, :3, 3], axis=-1).min() and "box" in says
    blender = builtin.write_scene(os.path.join(scene, "..", "b"), 8, splits={"train": 1})
    with pytest.raises(DataError, match="forward-facing captures"):
        scenes.resolve(ns.Config(scene_dir=blender, scene_space="ndc"))


def test_a_capture_whose_views_turn_beyond_what_ndc_holds_is_contracted(forward, tmp_path):
    """The forward-facing scene's cameras turned alternately left and right about their vertical axis: by 25 degrees
    every view is still within FORWARD_ANGLE of the mean, but its far image edge sees tan(25 + 19.8 deg) /
    tan(19.8 deg) = 2.76 times the mean camera's half-width at infinity, beyond NDC_REACH: contracted (NDC
    before); by 15 degrees, 1.93 times: NDC."""
    scene, _ = forward
    spaces = {}
    for turn in (25.0, 15.0):
        turned = shutil.copytree(scene, tmp_path / f"turned{turn:g}")
        rows = np.load(turned / "poses_bounds.npy")
        for k, row in enumerate(rows):
            a = np.radians(turn if k % 2 else -turn)
            R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # OpenGL: x right, y up
            m = row[:15].reshape(3, 5)
            m[:, :3] = np.stack([-R[:, 1], R[:, 0], R[:, 2]], 1)  # LLFF's columns: down, right, back
            rows[k, :15] = m.ravel()
        np.save(turned / "poses_bounds.npy", rows)
        poses, _, tan = scenes.views_of(str(turned))
        assert llff.view_angles(poses).max() == pytest.approx(turn, abs=0.01)
        expected = np.tan(np.radians(turn) + builtin.CAMERA_ANGLE_X / 2) / np.tan(builtin.CAMERA_ANGLE_X / 2)
        assert scenes.ndc_spread(poses, tan) == pytest.approx(expected, rel=1e-6)
        spaces[turn] = scenes.settings(str(turned))["scene_space"]
    assert spaces == {25.0: "contract", 15.0: "ndc"}, spaces


def test_the_ndc_box_holds_every_training_ray_of_the_forward_facing_scene_from_near_to_infinity(forward):
    """Views turned from the mean camera see beyond the NDC cube +-1 (the built-in scene's reach 1.49 in x', y'):
    the occupancy sampler's box holds every training ray whole, t' from 0 to 1, so that every pixel's surface lies
    where it samples (a grid of every cell occupied marches each ray from its near to its far)."""
    _, ckpt = forward
    cfg = ns.restore(ckpt).cfg
    views = scenes.load_views(cfg, "train")
    grid = ns.OccupancyGrid(cfg.bound, 16, "cpu")
    for k in range(len(views.poses)):
        camera = scenes.view_camera(views.camera, k)
        rays = ns.get_rays(camera.height, camera.width, camera.focal, views.poses[k], camera.center, camera.dist)
        rays_o, rays_d, viewdirs = ns.scene_rays(*(r.reshape(-1, 3) for r in rays), views.camera, cfg)
        idx, seg, _ = grid.segments(rays_o, rays_d, viewdirs, cfg.near, cfg.far, training=True)
        assert torch.equal(idx, torch.arange(len(rays_o)))  # every ray enters the box ...
        assert (seg.t_knots[:, 0] == 0).all() and (seg.t_knots[:, -1] >= 1 - 1e-6).all()  # ... and leaves it at t' 1
    assert cfg.scene_space == "ndc" and 1.4 < cfg.bound < 1.6


def test_a_near_or_far_that_leaves_no_interval_with_the_scenes_own_is_one_error_line(tmp_path, capsys):
    """--near 7 on a Blender scene (its far is 6): refused once the scene has said its far, naming whose is whose."""
    blender = builtin.write_scene(str(tmp_path / "b"), 16, splits={"train": 1, "val": 1, "test": 1})
    with pytest.raises(DataError, match=r"near 7 \(given\) is not below far 6 \(the scene's\)"):
        scenes.resolve(ns.Config(scene_dir=blender, near=7.0))
    assert scenes.resolve(ns.Config(scene_dir=blender, near=5.0))[0].far == 6.0
    user_error(capsys, ["--scene_dir", blender, "--far", "1.5", "--out_dir", str(tmp_path / "o")], ["far 1.5 (given)"])


def test_a_short_run_on_the_forward_facing_scene_learns_its_test_views(forward):
    """200 iterations in NDC reach 17.5 dB on the 3 test views (18.2 to 18.9 over seeds 0, 1, 2; an untrained
    network: 11.3 dB)."""
    _, ckpt = forward
    r = ns.run_eval(ckpt)
    restored = ns.restore(ckpt)
    views = scenes.load_views(restored.cfg, "test")
    torch.manual_seed(0)
    untrained = ns.evaluate(ns.make_model(restored.cfg), views, restored.cfg, None)["psnr"]
    assert r["psnr"] > 17.5 and r["psnr"] > untrained + 6, (r["psnr"], untrained)
    assert r["settings"]["testskip"] == 1 and len(r["views"]) == 3


@needs_juicebox
def test_a_short_run_on_a_real_capture_learns_it(tmp_path):
    """juicebox at 60 px, 200 iterations contracted: far above an untrained network on its test views (over seeds
    0, 1, 2: 14.8 to 15.5 dB, against 6.1)."""
    cfg = tiny_config(JUICEBOX, tmp_path, res=60, W=32, N_coarse=16, N_fine=16, batch_rays=256, lr=3e-3,
                      n_iters=200, warmup_iters=20, i_save=200, i_print=100, i_video=0)  # fmt: skip
    run = ns.train(cfg)
    restored = ns.restore(os.path.join(run, "latest.pt"))
    assert (restored.cfg.scene_space, restored.cfg.factor, restored.cfg.res, restored.cfg.bound) == (
        "contract",
        4,
        60,
        2,
    )
    views = scenes.load_views(restored.cfg, "test")
    assert views.images.shape == (8, 34, 60, 3)
    torch.manual_seed(0)
    untrained = ns.evaluate(ns.make_model(restored.cfg), views, restored.cfg, None)["psnr"]
    trained = ns.evaluate(restored.model, views, restored.cfg, None)["psnr"]
    assert trained > untrained + 4, (trained, untrained)


def wrong_shape(scene):
    np.save(os.path.join(scene, "poses_bounds.npy"), np.load(os.path.join(scene, "poses_bounds.npy"))[:, :15])


def an_image_missing(scene):
    for folder in ("images", "images_2"):
        os.remove(os.path.join(scene, folder, sorted(os.listdir(os.path.join(scene, folder)))[3]))


@pytest.mark.parametrize("breaks, words", [(wrong_shape, ["poses_bounds.npy", "17"]), (an_image_missing, ["images"])])
def test_a_bad_capture_is_one_error_line_naming_its_file(forward, tmp_path, monkeypatch, capsys, breaks, words):
    scene = str(tmp_path / "scene")
    shutil.copytree(forward[0], scene)
    breaks(scene)
    monkeypatch.chdir(tmp_path)
    user_error(capsys, ["train", "--scene_dir", scene], words)


# ----------------------------------------------------------------------------- captures through a lens
LENS_WIDTH, LENS_VIEWS = 32, 24


@pytest.fixture(scope="module")
def lens_scenes(tmp_path_factory):
    """The built-in COLMAP capture (a camera a view), 32 px: through its lens, and through pinholes."""
    root = tmp_path_factory.mktemp("lens")
    return {
        lens: builtin.write_colmap_scene(str(root / f"lens-{lens}"), LENS_WIDTH, LENS_VIEWS, 0, distortion=lens)
        for lens in (True, False)
    }


def lens_config(scene, out, **kw):
    base = dict(res=LENS_WIDTH, W=32, N_coarse=16, N_fine=16, batch_rays=256, lr=3e-3, n_iters=250, warmup_iters=20,
                i_save=250, i_print=100, testskip=0, i_video=0)  # fmt: skip
    return tiny_config(scene, out, **{**base, **kw})


def test_a_capture_through_a_lens_learns_as_a_pinhole_capture_does(lens_scenes, tmp_path):
    """250 iterations each: the distorted capture's test PSNR within 0.5 dB of the undistorted one's, and both
    learn the scene (over seeds 0, 1, 2: 18.2 to 19.0 dB, 0.09 to 0.13 dB apart; an untrained network: about 9 dB).
    That the lens is undone in every ray made, to 1e-4 px, is tests/test_rays.py's; at this size and length a run
    that drops the distortion scores no lower (docs/results.md, section 11), so this test does not ask it to."""
    psnr = {}
    for name, lens in (("lens", True), ("pinhole", False)):
        run = ns.train(lens_config(lens_scenes[lens], tmp_path / name))
        psnr[name] = ns.run_eval(os.path.join(run, "latest.pt"))["psnr"]
    assert abs(psnr["lens"] - psnr["pinhole"]) < 0.5 and min(psnr.values()) > 17.5, psnr


def test_a_fisheye_capture_learns_as_its_pinhole_twin_does(tmp_path):
    """The walk-around capture through its 150-degree fisheye and through a pinhole of the same focal length
    (which sees less around it), 32 px wide, 160 iterations each: test PSNRs within 1 dB of each other (0.07 to
    0.12 dB apart over seeds 0, 1, 2, each above 18.7 dB), both learning the scene. At this size and length the
    fisheye's images taken for a pinhole's score as well: that the rays are the lens's is
    tests/test_data_builtin.py's."""
    psnr = {}
    for name, fisheye in (("fisheye", True), ("pinhole", False)):
        scene = builtin.write_around_capture(str(tmp_path / name), LENS_WIDTH, fisheye=fisheye)
        run = ns.train(lens_config(scene, tmp_path / "out" / name, n_iters=160, i_save=160))
        psnr[name] = ns.run_eval(os.path.join(run, "latest.pt"))["psnr"]
    assert abs(psnr["fisheye"] - psnr["pinhole"]) < 1.0 and min(psnr.values()) > 17.0, psnr


def to_nerfstudio(colmap_scene, out):
    """The capture of a COLMAP folder as nerfstudio's ns-process-data writes it: one transforms.json, a frame
    each with its own fl_x fl_y cx cy w h k1 k2 k3 p1 p2 (OPENCV), OpenGL camera-to-world, file_path images/..."""
    s = colmap.read(colmap_scene)
    shutil.copytree(os.path.join(colmap_scene, "images"), os.path.join(out, "images"))
    frames = []
    for pose, (fx, fy, cx, cy), (k1, k2, p1, p2, k3), (h, w), name in zip(
        s["poses"], s["intrinsics"], s["distortion"], s["sizes"], s["names"]
    ):
        lens = dict(fl_x=fx, fl_y=fy, cx=cx, cy=cy, w=int(w), h=int(h), k1=k1, k2=k2, k3=k3, p1=p1, p2=p2)
        frames.append(dict(file_path=f"images/{os.path.splitext(name)[0]}", transform_matrix=pose.tolist(), **lens))
    with open(os.path.join(out, "transforms.json"), "w") as f:
        json.dump({"camera_model": "OPENCV", "frames": frames}, f)
    return out


@pytest.mark.parametrize("layout", ["colmap", "nerfstudio"])
def test_a_capture_folder_trains_evaluates_and_renders_from_its_folder_alone(lens_scenes, tmp_path, layout, capsys):
    """The distorted built-in capture, as COLMAP leaves it (images/, sparse/0/) and as nerfstudio's
    transforms.json: train, eval and render from the command line's words (main, in this process), with nothing but
    --scene_dir for the scene."""
    scene = lens_scenes[True] if layout == "colmap" else to_nerfstudio(lens_scenes[True], str(tmp_path / "ns"))
    cfg = lens_config(scene, tmp_path / "out", n_iters=100, i_save=100)
    scenes_own = ("near", "far", "bound", "factor", "testskip", "scene_space", "white_bkgd")  # left to the scene
    flags = cli_flags(cfg, **{k: None for k in scenes_own})
    assert ns.main(["train", *flags]) == 0
    said = capsys.readouterr().out
    where = "in NDC" if layout == "colmap" else "contracted"  # nerfstudio's has no depth bounds: all of space
    assert f"scene: {layout} capture" in said and where in said, said
    ckpt = str(tmp_path / "out" / "run" / "latest.pt")
    assert ns.main(["eval", "--checkpoint", ckpt]) == 0
    result = json.load(open(tmp_path / "out" / "run" / "eval_000100" / "results.json"))
    assert len(result["views"]) == 3 and result["psnr"] > 14.0, result["psnr"]  # an untrained network: about 9 dB
    assert ns.main(["render", "--checkpoint", ckpt, "--n_frames", "3"]) == 0
    frames = imageio.mimread(tmp_path / "out" / "run" / "render_000100.mp4")
    assert len(frames) == 3 and frames[0].shape[:2] == (LENS_WIDTH, 2 * LENS_WIDTH) and np.ptp(frames[0]) > 50


@pytest.mark.parametrize("layout", ["llff", "colmap", "nerfstudio", "synthetic"])
def test_a_run_reported_on_test_trains_on_every_view_of_a_capture_but_the_test_views(forward, lens_scenes, tmp_path,
                                                                                     layout):  # fmt: skip
    """The paper's protocol: a capture's run that reports on test trains on every view but every 8th (the val
    views too); one that chooses on val keeps them out. A Blender scene's val and test are views of their own:
    its run trains on its train split either way."""
    scene = {
        "llff": forward[0],
        "colmap": lens_scenes[False],
        "nerfstudio": lambda: to_nerfstudio(lens_scenes[False], str(tmp_path / "ns")),
        "synthetic": lambda: builtin.write_scene(str(tmp_path / "b"), 16, splits={"train": 3, "val": 2, "test": 2}),
    }[layout]
    scene = scene() if callable(scene) else scene
    for holdout in ("test", "val"):
        cfg, _ = scenes.resolve(tiny_config(scene, tmp_path / holdout, res=16, holdout=holdout))
        run = ns.Run(cfg)
        if layout == "synthetic":
            assert len(run.train_views.poses) == 3
            continue
        poses = scenes.cameras(scene, cfg.factor, spherical=cfg.scene_space != "ndc")[0]
        held = (0, 4) if holdout == "val" else (0,)
        trained = [k for k in range(len(poses)) if k % 8 not in held]
        assert len(run.train_views.poses) == len(trained) < len(poses)
        np.testing.assert_allclose(run.train_views.poses.numpy(), poses[trained], atol=1e-6)


def test_a_capture_whose_views_see_beyond_the_box_is_contracted(tmp_path):
    """The box is chosen where everything each view sees between its depth bounds lies inside it (scenes.in_box):
    the built-in walk-around scene with its far bounds cut to 4 (its cameras at radius 1: points 3 from the centre
    behind the object, beyond the box +-2) is contracted, though 4 is within its farthest camera's distance plus
    the box's half-diagonal (the rule before); cut to where every frustum's corners are inside, a box."""
    scene = builtin.write_around_scene(str(tmp_path / "around"), 16, n_views=16)
    rows = np.load(os.path.join(scene, "poses_bounds.npy"))
    poses, bounds = scenes.cameras(scene, 0, spherical=True)
    scale = bounds[0, 0] / rows[0, 15]  # the similarity the reader applies, to the bounds too
    fits = {}
    for far in (4.0, 1.2):
        rows[:, 16] = far / scale
        rows[:, 15] = np.minimum(rows[:, 15], 0.5 * rows[:, 16])
        np.save(os.path.join(scene, "poses_bounds.npy"), rows)
        cfg, says = scenes.resolve(ns.Config(scene_dir=scene, res=16))
        poses, bounds = scenes.cameras(scene, cfg.factor, spherical=True)
        np.testing.assert_allclose(bounds[:, 1], far, rtol=1e-6)
        # the far corners as the rays make them: the box holds them all, or some lie outside
        views = scenes.load_views(dataclasses.replace(cfg, scene_space="box"), "train")
        ends = []
        for k in range(len(views.poses)):
            camera = scenes.view_camera(views.camera, k)
            o, d = ns.get_rays(camera.height, camera.width, camera.focal, views.poses[k], camera.center, camera.dist)
            ends.append((o + far * d).reshape(-1, 3).abs().max().item())
        fits[far] = (cfg.scene_space, max(ends) <= scenes.CAPTURE_BOX)
    assert np.linalg.norm(poses[:, :3, 3], axis=-1).max() + scenes.CAPTURE_BOX * 3**0.5 > 4.0
    assert fits == {4.0: ("contract", False), 1.2: ("box", True)}, fits
