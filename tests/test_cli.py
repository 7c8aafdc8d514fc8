"""The command line: options from Config, presets, help, and every bad setting or checkpoint one
`error:` line with exit code 2 and nothing changed; main runs in-process, one subprocess checks
that no traceback reaches the terminal."""

import os

import pytest
import torch

import nerf_single as ns
from conftest import ROOT, cli_flags, run_cli, snapshot, user_error, write_scene
from data.builtin import prepare as builtin


def test_parse_args_types_every_config_field_kind():
    argv = "render --checkpoint x.pt --n_frames 7 --path arc --res 50 --lr 1e-3 --white_bkgd false --run_name r".split()
    cmd, opts, over = ns.parse_args(argv)
    assert (cmd, opts) == ("render", {"checkpoint": "x.pt", "n_frames": 7, "fps": 30, "camera_path": "arc"})
    assert over == {"res": 50, "lr": 1e-3, "white_bkgd": False, "run_name": "r"}
    assert ns.parse_args([]) == ("train", {}, {})


# fmt: off
BAD_SETTINGS = [  # the arguments after `train`, and what the error line says
    (["--bogus", "1"], "--bogus"), (["--res", "abc"], "--res"), (["--white_bkgd", "maybe"], "--white_bkgd"),
    (["--lr"], "--lr"), (["--near", "6", "--far", "2"], "near"), (["--near", "4", "--far", "4"], "near"),
    (["--near", "-1"], "near"), (["--N_coarse", "0"], "N_coarse"), (["--N_coarse", "2"], "N_coarse"),
    (["--N_fine", "0"], "N_fine"), (["--N_fine", "-1"], "N_fine"), (["--D", "4", "--skip", "3"], "skip"),
    (["--W_coarse", "1"], "W_coarse"), (["--sampler", "grid"], "sampler must be occupancy or uniform, got 'grid'"),
    (["--bound", "-1"], "bound"), (["--occ_res", "0"], "occ_res"), (["--occ_every", "0"], "occ_every"),
    (["--occ_decay", "1.5"], "occ_decay"), (["--occ_thresh", "-0.1"], "occ_thresh"), (["--T_min", "1"], "T_min"),
    (["--occ_res", "100", "--occ_block", "3"], "occ_block must divide occ_res, got 3 and 100"),
    (["--occ_block", "0"], "occ_block must be in"), (["--occ_samples", "-1"], "occ_samples must be in"),
    (["--occ_samples", "nan"], "occ_samples must be in"),
    # values that would exhaust memory, refused before anything is allocated
    (["--occ_res", "100000"], "occ_res must be in"), (["--W", "1000000"], "W must be in"),
    (["--D", "500"], "D must be in"), (["--res", "100000"], "res must be in"),
    (["--N_coarse", "5000"], "N_coarse must be in"), (["--N_fine", "100000"], "N_fine must be in"),
    (["--chunk", "10000000"], "chunk must be in"),
    (["--batch_rays", "10000000"], "batch_rays must be in"), (["--lr", "nan"], "lr must be positive"),
    (["--time_budget", "-1"], "time_budget must be in"),
]
# fmt: on


@pytest.mark.parametrize("args, words", BAD_SETTINGS)
def test_a_bad_setting_is_one_error_line_before_anything_is_read(tmp_path, monkeypatch, capsys, args, words):
    monkeypatch.chdir(tmp_path)  # no scene here: reading it would be the error instead
    user_error(capsys, ["train", *args], [words])
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "argv, word", [(["fly"], "fly"), (["eval"], "--checkpoint"), (["render", "--n_frames", "2"], "--checkpoint")]
)
def test_a_bad_command_is_one_error_line(capsys, argv, word):
    user_error(capsys, argv, [word])


def test_the_default_run_without_data_says_how_to_get_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    user_error(capsys, [], ["data/nerf_synthetic/lego", "data/README.md"])
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("W", "16", "W must be int, got '16'"),
        ("occ_res", 100000, "occ_res must be in"),
        ("white_bkgd", 1, "white_bkgd must be bool"),
        ("lr", None, "lr must be float"),
    ],
)
def test_a_checkpoint_config_of_the_wrong_type_or_size_is_refused(trained, tmp_path, capsys, field, value, words):
    user, _ = trained
    state = torch.load(user / "ckpts" / "run" / "latest.pt", weights_only=True)
    state["config"][field] = value
    torch.save(state, tmp_path / "edited.pt")
    for argv in (
        ["eval", "--checkpoint", str(tmp_path / "edited.pt")],
        ["train", "--resume", str(tmp_path / "edited.pt")],
    ):
        assert ns.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err


def broken_checkpoints(user, tmp_path):
    good = user / "ckpts" / "run" / "latest.pt"
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:1000])
    state = torch.load(good, weights_only=True)
    state["config"]["W"] = 32  # the weights are W=16
    torch.save(state, tmp_path / "wider.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    return {
        "missing.pt": ["not found"],
        "truncated.pt": ["cannot be read"],
        "wider.pt": ["architecture"],
        "foreign.pt": ["no mini-NeRF config"],
        "tensor.pt": ["no mini-NeRF config"],
    }


@pytest.mark.parametrize("cmd", ["eval", "render", "train"])
def test_bad_checkpoint_is_a_user_error_naming_it(trained, tmp_path, capsys, cmd):
    user, _ = trained
    cases = broken_checkpoints(user, tmp_path)
    before, ours = snapshot(user), snapshot(tmp_path)
    for name, words in cases.items():
        path = str(tmp_path / name)
        argv = {
            "eval": ["eval", "--checkpoint", path],
            "render": ["render", "--checkpoint", path, "--n_frames", "2"],
            "train": ["train", "--resume", path],
        }[cmd]
        user_error(capsys, argv, [path, *words])
    assert snapshot(user) == before and snapshot(tmp_path) == ours


def test_bad_scene_from_the_command_line_has_no_traceback(trained, tmp_path):
    user, cfg = trained
    p = run_cli("train", "--scene_dir", str(tmp_path / "nowhere"), *cli_flags(cfg, scene_dir=None), cwd=tmp_path)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    assert "nowhere" in p.stderr and not os.path.exists(tmp_path / "checkpoints")


def test_help_lists_every_config_field_with_its_comment(capsys):
    with pytest.raises(SystemExit):
        ns.main(["train", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    source = open(os.path.join(ROOT, "nerf_single.py")).read()
    for f in ns.fields(ns.Config):
        line = next(x for x in source.splitlines() if x.strip().startswith(f"{f.name}: "))
        comment = line.split("#", 1)[1].strip()
        assert f"--{f.name}" in help_text and f"{comment} [{f.default!r}]" in help_text, f.name


def test_a_preset_sets_its_fields_under_the_ones_given(monkeypatch):
    seen = []
    monkeypatch.setattr(ns, "train", lambda cfg, resume=None, view=None: seen.append(cfg))
    assert ns.main(["--preset", "demo", "--n_iters", "7"]) == 0
    want = ns.Config(**{**ns.PRESETS["demo"], "n_iters": 7})
    assert seen == [want] and want.scene_dir == "builtin" and want.n_iters == 7
    assert ns.main(["train", "--preset", "cpu"]) == 0 and seen[-1] == ns.Config(**ns.PRESETS["cpu"])
    assert ns.main([]) == 0 and seen[-1] == ns.Config()  # no preset: Config's defaults
    assert ns.main(["--preset", "nope"]) == 2


def test_a_preset_reads_a_capture_narrower_than_its_res_at_the_images_width(monkeypatch, tmp_path, capsys):
    """capture-cpu's 240 px on a forward-facing capture 24 px wide (and cpu's 100 on a Blender scene 8 px wide)
    takes the images' own width (a COLMAP capture's too); a --res given is the user's: one that would upsample is
    still refused."""
    seen = []
    monkeypatch.setattr(ns, "train", lambda cfg, resume=None, view=None: seen.append(cfg))
    capture = builtin.prepare(24, str(tmp_path), "forward")
    write_scene(str(tmp_path / "blender"))
    assert ns.main(["--preset", "capture-cpu", "--scene_dir", capture]) == 0 and seen[-1].res == 24
    assert ns.main(["--preset", "capture-cpu", "--scene_dir", capture, "--factor", "2"]) == 0 and seen[-1].res == 12
    assert ns.main(["--preset", "cpu", "--scene_dir", str(tmp_path / "blender")]) == 0 and seen[-1].res == 8
    lenses = builtin.prepare(24, str(tmp_path), "colmap")  # a lens a view, every camera 24 px wide
    assert ns.main(["--preset", "capture-cpu", "--scene_dir", lenses]) == 0 and seen[-1].res == 24
    assert ns.main(["--preset", "capture-cpu", "--scene_dir", capture, "--res", "16"]) == 0 and seen[-1].res == 16
    monkeypatch.undo()
    assert ns.main(["--preset", "capture-cpu", "--scene_dir", capture, "--res", "240", "--out_dir", str(tmp_path)]) == 2
    assert "res=240 is larger than" in capsys.readouterr().err


def test_the_paper_preset_is_the_papers_training(monkeypatch):
    """--preset paper against the paper's own numbers (section 5.3 and Appendix A), written here from
    the paper: a preset that kept a default of ours (the occupancy sampler, a warm-up, the EMA, bf16,
    400 px) fails."""
    seen = []
    monkeypatch.setattr(ns, "train", lambda cfg, resume=None, view=None: seen.append(cfg))
    assert ns.main(["--preset", "paper"]) == 0
    paper = {"sampler": "uniform", "N_coarse": 64, "N_fine": 128, "batch_rays": 4096, "L_pos": 10, "L_dir": 4,
             "D": 8, "W": 256, "W_coarse": 0, "skip": 4, "lr": 5e-4, "warmup_iters": 0, "precision": "fp32",
             "res": 800, "near": 2.0, "far": 6.0, "white_bkgd": True, "random_bkgd": False}  # fmt: skip
    cfg = seen[0]
    assert {k: getattr(cfg, k) for k in paper} == paper
    assert ns.get_lr(0, cfg.lr, cfg.warmup_iters, cfg.lr_decay) == 5e-4 and ns.get_lr(
        cfg.n_iters, cfg.lr, cfg.warmup_iters, cfg.lr_decay
    ) == pytest.approx(5e-5)  # decays to 5e-5
    model = torch.nn.Linear(2, 2)
    ema = ns.EMA(model, cfg.ema_decay)
    with torch.no_grad():
        model.weight.add_(1.0)
    ema.update(model)
    assert torch.equal(ema.shadow.weight, model.weight)  # the evaluated weights are the raw ones


def test_a_preset_with_resume_is_refused(tmp_path, capsys):
    assert ns.main(["train", "--resume", "x.pt", "--preset", "demo"]) == 2
    assert "--preset is for a new run" in capsys.readouterr().err
