"""Every `onepose` command: the documented flags parse into its dataclass, --help works, and bad input gives one
line `onepose <command>: error: ...` with exit status 2 (command line) or 1 (input), never a traceback."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from onepose_jax.cli import bench, convert, demo, evaluate, render, report
from onepose_jax.cli import train as train_cli
from onepose_jax.cli._args import UsageError
from onepose_jax.cli.main import is_user_error, main

COMMANDS = ("bench", "convert", "demo", "estimate", "evaluate", "evaluate-matcher", "evaluate-poses", "evaluate-sfm",
            "import-model", "reconstruct", "render", "report", "train")

# ------------------------------------------------------------------------------------ documented flags


def test_render_flags():
    a = render.parse_args("--out D --objects val --preset tiny --frames 32 --jobs 1 --no-occluder --set default".split())
    assert (a.out, a.objects, a.preset, a.frames, a.jobs, a.no_occluder, a.set) == (
        Path("D"), "val", "tiny", 32, 1, True, "default")
    a = render.parse_args("--out D -j 2 --test-frames 3 --seed 4 --supersample 2 --crop-style render --crop-depth "
                          "--no-degrade".split())
    assert (a.jobs, a.test_frames, a.seed, a.supersample, a.crop_style, a.crop_depth, a.no_degrade) == (
        2, 3, 4, 2, "render", True, True)
    assert not a.no_occluder and a.objects is None and a.preset is None


def test_the_command_list_is_complete():
    from onepose_jax.cli.main import _commands

    assert tuple(_commands()) == COMMANDS


def test_reconstruct_flags():
    """The SfM's flags are the fields of `ReconstructConfig` (one definition, its help text the field's)."""
    from onepose_jax.cli import reconstruct
    from onepose_jax.sfm.config import ReconstructConfig

    a = reconstruct.parse_args("CAP --out M --sequences 0 1 --weights W --down-ratio 2 --covis-num 6 --every-neighbour "
                               "--verification known-poses --no-refine --force --no-progress".split())
    assert a == reconstruct.ReconstructArgs(capture=Path("CAP"), out=Path("M"), weights=Path("W"), force=True,
                                            no_progress=True,
                                            sfm=ReconstructConfig(sequences=(0, 1), down_ratio=2, covis_num=6,
                                                                  every_neighbour=True, verification="known-poses",
                                                                  refine=False))
    assert reconstruct.parse_args("CAP --side 256".split()).sfm.side == 256
    assert reconstruct.parse_args("CAP --image-size 192".split()).sfm.side == 192  # the old name, an alias
    assert reconstruct.parse_args("CAP --matcher-weights W".split()).matcher_weights == Path("W")
    d = reconstruct.parse_args(["CAP"])
    assert d.sfm == ReconstructConfig() and d.matcher_weights is None  # side None: the matcher's trained side


def test_estimate_flags():
    """--side, --batch, --crop and --no-refine are the fields of `pose.EstimateConfig`."""
    from onepose_jax.cli import estimate
    from onepose_jax.pose.estimate import EstimateConfig

    a = estimate.parse_args("M S1 S2 --out O --weights W --baseline sift --side 128 --thr 0.2 --pnp-threshold 8 "
                            "--no-refine --batch 8 --no-pictures --capture C".split())
    assert a == estimate.EstimateArgs(model=Path("M"), sequences=(Path("S1"), Path("S2")), out=Path("O"),
                                      weights=Path("W"), baseline="sift", thr=0.2, pnp_threshold=8.0,
                                      no_pictures=True, capture=Path("C"),
                                      estimate=EstimateConfig(side=128, batch=8, refine=False))
    assert estimate.parse_args("M S --size 192 --crop detect".split()).estimate == EstimateConfig(side=192,
                                                                                               crop="detect")
    d = estimate.parse_args(["M", "S"])
    assert d.weights is None and d.baseline == "none" and d.estimate == EstimateConfig()
    from onepose_jax.ops.pnp import PnPConfig
    from onepose_jax.pose.estimate import ESTIMATE_PNP

    assert PnPConfig(method=d.pnp, threshold_px=d.pnp_threshold) == ESTIMATE_PNP == EstimateConfig().pnp
    assert not d.no_pictures and d.capture is None


def test_evaluate_matcher_flags():
    from onepose_jax.cli import evaluate_matcher

    a = evaluate_matcher.parse_args("A B --models M N --weights W --out O --side 128 --frames 4 --px 2 --thr 0.3 "
                                    "--no-sift".split())
    assert a == evaluate_matcher.EvaluateMatcherArgs(captures=(Path("A"), Path("B")), models=(Path("M"), Path("N")),
                                                     weights=Path("W"), out=Path("O"), side=128, frames=4, px=2.0,
                                                     thr=0.3, no_sift=True)


def test_evaluate_flags():
    a = evaluate.parse_args("--captures A B --weights W --side 256 --thr 0.2 0.5 --pictures --no-sift --no-stereo "
                            "--seed 1 --out O --rendered 3 --homography 2".split())
    assert a == evaluate.EvaluateArgs(captures=(Path("A"), Path("B")), weights=Path("W"), side=256, rendered=3,
                                      homography=2, no_stereo=True, no_sift=True, thr=(0.2, 0.5), pictures=True,
                                      seed=1, out=Path("O"))
    d = evaluate.parse_args([])
    assert d.captures == () and d.thr == () and d.weights is None and d.side == 192 and d.out == Path("out/evaluate")
    assert not (d.pictures or d.no_sift or d.no_stereo)


def test_demo_flags():
    a = demo.parse_args("--out O --object vase --side 128 --preset tiny --weights W --loftr-weights L --no-sift".split())
    assert a == demo.DemoArgs(out=Path("O"), object="vase", side=128, preset="tiny", weights=Path("W"),
                              loftr_weights=Path("L"), no_sift=True)
    assert demo.parse_args([]) == demo.DemoArgs()


def test_evaluate_poses_flags():
    from onepose_jax.cli import evaluate_poses
    from onepose_jax.pose.estimate import EstimateConfig
    from onepose_jax.pose.lifted import LiftConfig
    from onepose_jax.pose.matchers import MatchSelection

    a = evaluate_poses.parse_args("C1 C2 --out O --weights W --loftr-weights L --side 128 --crop detect --no-sift "
                                  "--force --no-refine --matches both --pnp reference --pnp-threshold 3.3 --thr 0.2 "
                                  "--top-k 40 --lift.views 5 --analyse".split())
    assert a == evaluate_poses.EvaluatePosesArgs(
        captures=(Path("C1"), Path("C2")), out=Path("O"), weights=Path("W"), loftr_weights=Path("L"), no_sift=True,
        force=True, estimate=EstimateConfig(side=128, crop="detect", refine=False, matches="both"), thr=0.2,
        pnp="reference", pnp_threshold=3.3, select=MatchSelection(top_k=40), lift=LiftConfig(views=5), analyse=True)
    d = evaluate_poses.parse_args([])
    assert d.captures == () and d.estimate == EstimateConfig() and not d.no_sift and d.thr is None
    assert evaluate_poses.parse_args(["--size", "192"]).estimate.side == 192  # the old name, an alias


def test_bench_flags():
    a = bench.parse_args("nets --reference-repo P --threads 1 --points 2000 --thresholds 0 --repeats 3 --no-stages "
                         "--max-matches default --dtype bfloat16 --json F --models matcher".split())
    assert a == bench.BenchArgs(what="nets", reference_repo=Path("P"), threads=1, repeats=3, points=(2000,),
                                thresholds=("0",), dtype="bfloat16", max_matches="default", models=("matcher",),
                                no_stages=True, json=Path("F"))
    a = bench.parse_args("nets --points 2000 15000 --thresholds config 0 --max-matches 64 --models matcher loftr "
                         "--precision highest --warmup 0".split())
    assert (a.points, a.thresholds, a.max_matches, a.models, a.precision, a.warmup) == (
        (2000, 15000), ("config", "0"), 64, ("matcher", "loftr"), "highest", 0)
    assert bench.parse_args(["nets"]).max_matches == "auto"


def test_report_flags():
    """The thresholds' flags are the fields of `eval.metrics.Thresholds`."""
    from onepose_jax.eval.metrics import REFERENCE_THRESHOLDS as ref
    from onepose_jax.eval.metrics import Thresholds

    a = report.parse_args("F --cm-degree 2 10 --proj2d-px 10 --add-fraction 0.2".split())
    assert a == report.ReportArgs(results=Path("F"),
                                  thresholds=Thresholds(cm_degree=(2.0, 10.0), add_fraction=0.2, proj2d_px=10.0))
    assert report.parse_args(["F"]).thresholds == ref  # the defaults are the reference's thresholds


def test_convert_flags():
    a = convert.parse_args("--input X --output Y".split())
    assert a == convert.ConvertArgs(input=Path("X"), output=Path("Y"))
    a = convert.parse_args(["--input", "X", "--output", "Y", "--model", "matcher", "--preset", "matcher_tiny",
                            "--strip-prefix", "", "--temp-bug-fix", "true", "--overwrite"])
    assert (a.model, a.preset, a.strip_prefix, a.temp_bug_fix, a.overwrite) == ("matcher", "matcher_tiny", "",
                                                                                   "true", True)


def test_train_flags():
    what, a = train_cli.parse_args("loftr --workdir W --task.captures A B --task.size 192 --val-every 150 --lr 1e-3 "
                                   "--schedule cosine --warmup-steps 50 --cosine-final-ratio 0.02 --max-steps 3600 "
                                   "--seed 1 --task.data-seed 1 --init I --no-tensorboard".split())
    from onepose_jax.train.config import LOFTR_TINY_TRAIN

    assert what == "loftr" and a.init == "I" and a.preset == "loftr_sfm_tiny"
    assert a.task.captures == ("A", "B") and a.task.size == 192 and a.task.data_seed == 1
    t = a.train
    assert (t.workdir, t.val_every, t.max_steps, t.seed, t.tensorboard) == ("W", 150, 3600, 1, False)
    assert (t.optim.lr, t.optim.schedule, t.optim.warmup_steps, t.optim.cosine_final_ratio) == (
        1e-3, "cosine", 50, 0.02)
    assert t.batch_size == LOFTR_TINY_TRAIN.batch_size  # the rest: the preset's
    what, a = train_cli.parse_args("matcher --workdir M --task.captures A --task.loftr random".split())
    assert what == "matcher" and a.task.loftr == "random" and a.train.optim.accum_steps == 2
    what, a = train_cli.parse_args("export --workdir W --out O --step last --overwrite".split())
    assert (what, a.workdir, a.out, a.step, a.overwrite) == ("export", "W", "O", "last", True)
    with pytest.raises(UsageError, match="unknown network"):
        train_cli.parse_args(["nosuch"])


# ------------------------------------------------------------------------------------------------- help


@pytest.mark.parametrize("argv", [[c, "--help"] for c in COMMANDS] + [["train", "loftr", "--help"],
                                                                      ["train", "export", "-h"], ["--help"], []])
def test_help_exits_0(argv, capsys):
    assert main(argv) == 0
    assert "usage" in capsys.readouterr().out.lower() or argv[0] == "train"


def test_top_level_help_is_fast_and_imports_no_jax():
    code = ("import sys; from onepose_jax.cli.main import main; rc = main(['--help']); "
            "heavy = [m for m in ('jax', 'torch', 'cv2', 'flax') if m in sys.modules]; "
            "assert rc == 0 and not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=60)


# ------------------------------------------------------------------------------------------- bad inputs


def _bad_inputs(tmp: Path) -> list[tuple[list[str], int, str]]:
    (tmp / "empty.json").write_text("")
    (tmp / "bad.json").write_text("{not json")
    (tmp / "list.json").write_text("[1, 2]")
    (tmp / "afile").write_text("")
    afile = str(tmp / "afile")
    return [
        (["estimate", str(tmp), str(tmp), "--out", afile], 2, "--out " + afile + " is a file"),
        (["evaluate-poses", "--out", afile], 2, "is a file, not a folder"),
        (["demo", "--out", afile], 2, "is a file, not a folder"),
        (["render", "--out", afile], 2, "is a file, not a folder"),
        (["reconstruct", str(tmp), "--out", afile], 1, "no box3d_corners.txt"),  # the capture is checked first
        (["evaluate", "--out", afile], 2, "is a file, not a folder"),
        (["evaluate", "--rendered", "0", "--homography", "0", "--no-stereo", "--out", str(tmp / "e")], 2,
         "nothing to evaluate"),
        (["report", str(tmp / "missing.json")], 1, "missing.json"),
        (["report", str(tmp / "bad.json")], 1, "bad.json: not a results JSON"),
        (["report", str(tmp / "empty.json")], 1, "empty.json: not a results JSON"),
        (["report", str(tmp / "list.json")], 1, "list.json: not a results JSON"),
        (["report", str(tmp)], 1, "a folder"),
        (["render", "--out", str(tmp / "r"), "--set", "nosuch"], 1, "no bundled set 'nosuch'"),
        (["render", "--out", str(tmp / "r"), "--preset", "nosuch"], 2, "unknown capture preset 'nosuch'"),
        (["render", "--out", str(tmp / "r"), "--objects", "teapot"], 2, "no object 'teapot'"),
        (["render", "--out", str(tmp / "r"), "--jobs", "0"], 2, "--jobs must be >= 1"),
        (["render", "--out", str(tmp / "r"), "--test-frames", "0"], 2, "test_frames must be >= 1"),
        (["evaluate", "--weights", "/nonexistent", "--out", str(tmp / "e")], 1, "/nonexistent: no such checkpoint"),
        (["evaluate", "--size", "60", "--out", str(tmp / "e")], 2, "--side must be a multiple of 8 and >= 8"),
        (["evaluate", "--captures", str(tmp), "--out", str(tmp / "e")], 1, "no render.json"),
        (["demo", "--object", "teapot", "--out", str(tmp / "d")], 2, "not a bundled validation object"),
        (["demo", "--weights", str(tmp / "none"), "--out", str(tmp / "d")], 1, "no such checkpoint folder"),
        (["convert", "--input", "/nonexistent", "--output", str(tmp / "o")], 1, "/nonexistent: no such file"),
        (["bench", "nets", "--models", "matcher"], 2, "needs --reference-repo"),
        (["bench", "pose", "--model", str(tmp)], 2, "needs --reference-repo, --model and --sequence"),
        (["bench", "nets", "--reference-repo", str(tmp)], 1, "not a OnePose_Plus_Plus checkout"),
        (["bench", "nets", "--max-matches", "-3"], 2, "--max-matches must be"),
        (["train", "nosuch"], 2, "unknown network 'nosuch'"),
        (["reconstruct", str(tmp / "nocap"), "--out", str(tmp / "m")], 1, "no box3d_corners.txt"),
        (["reconstruct", str(tmp), "--out", str(tmp / "m"), "--down-ratio", "0"], 2, "--down-ratio must be >= 1"),
        (["reconstruct", str(tmp), "--out", str(tmp / "m"), "--weights", str(tmp / "none")], 1,
         "no box3d_corners.txt"),
        (["import-model", str(tmp), "--out", str(tmp / "m")], 1, "not a reference SfM output folder"),
        (["evaluate-sfm", "--crop-size", "60", "--out", str(tmp / "m")], 2, "--crop-size must be"),
        (["evaluate-matcher", str(tmp), "--models", "A", "B", "--weights", str(tmp)], 2, "names 2 object models for 1"),
        (["estimate", str(tmp), str(tmp), "--size", "100"], 2, "--side must be a multiple of 8"),
        (["reconstruct", str(tmp), "--side", "100"], 2, "--side must be a multiple of 8"),
        (["estimate", str(tmp), str(tmp), "--batch", "0"], 2, "--batch must be >= 1"),
        (["estimate", str(tmp), str(tmp), "--pnp-threshold", "-1"], 2, "--pnp-threshold must be > 0"),
        (["estimate", str(tmp), str(tmp), "--pnp-threshold", "nan"], 2, "--pnp-threshold must be > 0"),
        (["estimate", str(tmp), str(tmp), "--thr", "2"], 2, "--thr must be in [0, 1]"),
        (["estimate", str(tmp), str(tmp), "--crop", "box"], 2, "--crop"),
        (["reconstruct", str(tmp), "--covis-num", "0"], 2, "--covis-num must be >= 1"),
        (["evaluate-sfm", "--down-ratio", "0", "--out", str(tmp / "m")], 2, "--down-ratio must be >= 1"),
        (["demo", "--size", "60"], 2, "--side must be a multiple of 8 and >= 64"),
        (["evaluate-poses", "--size", "60"], 2, "--side must be a multiple of 8 and >= 64"),
        (["evaluate-poses", str(tmp / "nocap")], 1, "no box3d_corners.txt"),
        (["evaluate-poses", "--weights", str(tmp / "none")], 1, "no such checkpoint folder"),
        (["demo", "--loftr-weights", str(tmp / "none")], 1, "no such checkpoint folder"),
        (["estimate", str(tmp), str(tmp)], 1, "not a sequence folder of the OnePose layout"),
        (["estimate", str(tmp), str(tmp), "--weights", str(tmp / "none")], 1, "no such checkpoint folder"),
        (["evaluate-matcher", str(tmp), "--models", str(tmp / "none"), "--weights", str(tmp)], 1,
         "no such object model folder"),
        (["evaluate-matcher", str(tmp), "--models", str(tmp), "--weights", str(tmp / "none")], 1,
         "no such checkpoint folder"),
        (["evaluate-sfm", "--objects", "teapot", "--out", str(tmp / "m")], 2, "no bundled object"),
        (["train", "export", "--workdir", str(tmp), "--out", str(tmp / "x")], 1, "not a `onepose train` run"),
        (["train", "curve", "--workdir", str(tmp), "--out", str(tmp / "x.png")], 2, "must be a run folder"),
    ]


def test_bad_inputs_give_one_line_and_exit_status(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("ONEPOSE_DEBUG", raising=False)
    for argv, status, words in _bad_inputs(tmp_path):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == status, (argv, rc, err)
        assert err.startswith(f"onepose {argv[0]}: error: ") and words in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (argv, err)
    assert not any((tmp_path / d).exists() for d in ("r", "e", "m"))  # nothing ran, nothing written


def test_parse_errors_exit_2_with_one_line(capsys, monkeypatch):
    """tyro's error panel becomes one line naming the flag and the problem, with the help hint."""
    monkeypatch.delenv("ONEPOSE_DEBUG", raising=False)
    cases = [
        (["report"], "onepose report: error: ", "(see onepose report --help)"),  # missing positional
        (["render", "--out", "x", "--no-such-flag"], "onepose render: error: ", "Unrecognized options: --no-such-flag"),
        (["render", "--out", "x", "--frames", "abc"], "onepose render: error: ", "Error parsing --frames"),
        (["bench", "nets", "--dtype", "float16"], "onepose bench: error: ", "--dtype"),
        (["convert", "--input", "X", "--output", "Y", "--preset", "LOFTR_SFM"], "onepose convert: error: ",
         "--preset"),  # choices are lower-case
        (["train", "loftr", "--lr", "x"], "onepose train: error: ", "Error parsing --lr"),
    ]
    for argv, start, words in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith(start) and words in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and not set("│╭╰─") & set(err), (argv, err)
    assert main(["nosuch"]) == 2
    assert "unknown command 'nosuch'" in capsys.readouterr().err
    assert main(["render", "--help"]) == 0
    assert "usage: onepose render" in capsys.readouterr().out


def test_debug_shows_the_traceback(tmp_path, capsys, monkeypatch):
    missing = str(tmp_path / "missing.json")
    monkeypatch.delenv("ONEPOSE_DEBUG", raising=False)
    for argv in (["--debug", "report", missing], ["report", missing, "--debug"]):
        with pytest.raises(FileNotFoundError, match="missing.json"):
            main(argv)
    monkeypatch.setenv("ONEPOSE_DEBUG", "1")
    with pytest.raises(FileNotFoundError):
        main(["report", missing])
    # as a process (a check that fails before any heavy import, so it takes a second)
    env = {**os.environ, "ONEPOSE_DEBUG": "0"}
    argv = [sys.executable, "-m", "onepose_jax.cli.main", "render", "--out", str(tmp_path / "r"), "--jobs", "0"]
    proc = subprocess.run([*argv, "--debug"], capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 1 and "Traceback" in proc.stderr and "UsageError: --jobs must be >= 1" in proc.stderr
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        "onepose render: error: --jobs must be >= 1, got 0"]


def test_bugs_keep_their_traceback(monkeypatch):
    def broken(argv):
        np.zeros(2).reshape(3)  # a ValueError from numpy: a bug, not bad input

    monkeypatch.delenv("ONEPOSE_DEBUG", raising=False)
    monkeypatch.setattr(report, "run", broken)
    with pytest.raises(ValueError, match="reshape"):
        main(["report", "x"])
    monkeypatch.setattr(report, "run", lambda argv: {}["key"])
    with pytest.raises(KeyError):
        main(["report", "x"])


def test_ctrl_c_exits_130(monkeypatch, capsys):
    def interrupted(argv):
        raise KeyboardInterrupt

    monkeypatch.delenv("ONEPOSE_DEBUG", raising=False)
    monkeypatch.setattr(report, "run", interrupted)
    assert main(["report", "x"]) == 130
    assert capsys.readouterr().err.strip() == "onepose report: interrupted"


def test_which_errors_are_user_errors():
    from onepose_jax.data.validate import CaptureError
    from onepose_jax.nets.checkpoint import CheckpointError
    from onepose_jax.nets.configs import preset
    from onepose_jax.nets.torch_reader import TorchCheckpointError

    for err in (CaptureError("x"), CheckpointError("x"), TorchCheckpointError("x"), UsageError("x"),
                FileNotFoundError(2, "No such file", "f"), PermissionError("p"), IsADirectoryError("d"),
                NotADirectoryError("d"), FileExistsError("e"), OSError(28, "No space left on device"),
                OSError(30, "Read-only file system")):
        assert is_user_error(err), err
    assert not is_user_error(OSError(5, "Input/output error"))
    assert not is_user_error(KeyError("k")) and not is_user_error(TypeError("t"))
    with pytest.raises(ValueError) as bad_json:
        json.loads("")
    assert is_user_error(bad_json.value)
    with pytest.raises(ValueError) as ours:
        preset("nosuch")
    assert is_user_error(ours.value)  # a plain ValueError raised by our own code
    with pytest.raises(ValueError) as numpy_bug:
        np.zeros(2).reshape(3)
    assert not is_user_error(numpy_bug.value)  # raised inside numpy: a bug


# ------------------------------------------------------------------------------------------------ presets


def test_preset_registries():
    from onepose_jax.nets import configs
    from onepose_jax.train import config as train_config

    assert set(configs.PRESETS) == set(configs.PresetName.__args__)
    assert configs.preset("loftr_sfm") is configs.LOFTR_SFM and configs.preset("MATCHER_TINY") is configs.MATCHER_TINY
    with pytest.raises(ValueError, match="unknown network preset 'nosuch'; presets: loftr_outdoor, loftr_sfm"):
        configs.preset("nosuch")
    with pytest.raises(ValueError, match="preset matcher is a MatcherConfig, not a LoFTRConfig"):
        configs.preset("matcher", configs.LoFTRConfig)
    assert train_config.train_preset("loftr_tiny") is train_config.LOFTR_TINY_TRAIN
    assert train_config.TRAIN_PRESETS["matcher_tiny"] is train_config.MATCHER_TINY_TRAIN
    with pytest.raises(ValueError, match="unknown training preset 'x'; presets: loftr_tiny"):
        train_config.train_preset("x")


# ----------------------------------------------------------------------------- demo/evaluate: one pipeline


def test_demo_and_evaluate_tables_come_from_the_shared_report():
    from onepose_jax.eval import match_eval as me

    fig = {"n_pairs": 8, "precision": 0.823, "precision_pooled": 0.8, "precision_strict": 0.1,
           "matches_per_pair": 325.5, "auc@5": 0.329, "auc@10": 0.586, "auc@20": 0.793}
    report = {"results": {"loftr": {"rendered": fig}, "sift": {"rendered": {**fig, "precision": 0.768}}},
              "breakdown": {}}
    # the README's demo table
    assert me.summary_table(report).splitlines() == [
        "matcher   precision@3px  matches/pair   AUC@5  AUC@10  AUC@20",
        "loftr             0.823         325.5   0.329   0.586   0.793",
        "sift              0.768         325.5   0.329   0.586   0.793"]
    lines = me.results_table(report).splitlines()
    assert lines[0].split() == ["matcher", "set", "pairs", "precision", "pooled", "at", "1px", "matches", "AUC@5",
                                "AUC@10", "AUC@20"]
    assert lines[1].split()[:4] == ["loftr", "rendered", "8", "0.823"]
