"""The program on each kind of scene it reads: what it decides from a scene's cameras (NDC for
forward-facing captures, a box around the object otherwise), and short runs on the built-in
forward-facing scene and on a real capture, whose bad input is one error line."""

import os
import shutil

import numpy as np
import pytest
import torch

import nerf_single as ns
from conftest import JUICEBOX, needs_juicebox, tiny_config, user_error
from data import llff
from data.builtin import prepare as builtin


@pytest.fixture(scope="module")
def forward(tmp_path_factory):
    """The built-in forward-facing scene in the LLFF layout, 32 px wide, and a run of 300 iterations on it."""
    root = tmp_path_factory.mktemp("forward")
    scene = builtin.write_forward_scene(str(root / "scene"), 32)
    cfg = tiny_config(scene, root / "out", res=32, W=32, N_coarse=16, N_fine=16, batch_rays=512, lr=3e-3,
                      n_iters=300, warmup_iters=20, i_save=300, i_print=100, precision="bf16", testskip=0)  # fmt: skip
    ns.train(cfg)
    return scene, str(root / "out" / "run" / "latest.pt")


def test_a_forward_facing_capture_takes_ndc_and_one_that_walks_around_a_box(forward):
    scene, _ = forward
    cfg, says = ns.resolve_scene(ns.Config(scene_dir=scene))
    assert (cfg.scene_space, cfg.near, cfg.far, cfg.bound, cfg.white_bkgd, cfg.testskip) == ("ndc", 0, 1, 1, False, 1)
    assert cfg.factor == 2  # the smallest images there are: the 16-px images_2/
    assert ns.resolve_scene(ns.Config(scene_dir=scene, res=32))[0].factor == 1  # 32 px: images/, not upsampled
    assert says == "llff capture, views within 10 degrees of their mean: forward-facing, in NDC"
    boxed, says = ns.resolve_scene(ns.Config(scene_dir=scene, scene_space="box"))
    cams = llff.cameras(scene, boxed.factor, spherical=True)
    assert boxed.scene_space == "box" and boxed.near == pytest.approx(0.9 * cams["bounds"].min())
    assert boxed.far > 2 * np.linalg.norm(cams["poses"][:, :3, 3], axis=-1).min() and "box" in says
    blender = builtin.write_scene(os.path.join(scene, "..", "b"), 8, splits={"train": 1})
    with pytest.raises(ns.UserError, match="forward-facing captures"):
        ns.resolve_scene(ns.Config(scene_dir=blender, scene_space="ndc"))


def test_a_short_run_on_the_forward_facing_scene_learns_its_test_views(forward):
    """300 iterations in NDC reach 18 dB on the 3 test views (an untrained network: about 9 dB)."""
    _, ckpt = forward
    r = ns.run_eval(ckpt)
    restored = ns.restore(ckpt)
    views = ns.load_views(restored.cfg, "test")
    torch.manual_seed(0)
    untrained = ns.evaluate(ns.make_model(restored.cfg), views, restored.cfg, None)["psnr"]
    assert r["psnr"] > 18.0 and r["psnr"] > untrained + 6, (r["psnr"], untrained)
    assert r["settings"]["testskip"] == 1 and len(r["views"]) == 3


@needs_juicebox
def test_a_short_run_on_a_real_capture_learns_it(tmp_path):
    """juicebox at 60 px, 200 iterations in its box: far above an untrained network on its test views."""
    cfg = tiny_config(JUICEBOX, tmp_path, res=60, W=32, N_coarse=16, N_fine=16, batch_rays=512, lr=3e-3,
                      n_iters=200, warmup_iters=20, i_save=200, i_print=100, precision="bf16")  # fmt: skip
    run = ns.train(cfg)
    restored = ns.restore(os.path.join(run, "latest.pt"))
    assert (restored.cfg.scene_space, restored.cfg.factor, restored.cfg.res, restored.cfg.bound) == ("box", 4, 60, 2)
    views = ns.load_views(restored.cfg, "test")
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
