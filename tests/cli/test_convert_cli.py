"""`onepose convert`: full-size reference layouts end to end, reduced presets, and one-line errors."""

import json

import numpy as np
import pytest
from onepose_jax.cli import convert as convert_cli
from onepose_jax.cli.main import main

REF_NAMES = {"loftr_sfm": "LoFTR_for_OnePose_Plus", "loftr_outdoor": "LoFTR_outdoor", "matcher": "OnePosePlus_model"}


def _save_layout(torch, path, keys, *, lightning=True, seed=0):
    """torch.save a state_dict of the given key -> shape layout (random floats, int64 num_batches_tracked)."""
    gen = torch.Generator().manual_seed(seed)
    sd = {}
    for k, shape in keys.items():
        sd[("matcher." if lightning else "") + k] = (
            torch.tensor(5, dtype=torch.int64) if k.endswith("num_batches_tracked") else torch.randn(shape, generator=gen))
    obj = {"epoch": 7, "global_step": 70, "state_dict": sd, "hyper_parameters": {"lr": 1e-3}} if lightning else sd
    torch.save(obj, path)
    return sd


def test_listed_by_the_dispatcher(capsys):
    assert main([]) == 0
    assert "convert" in capsys.readouterr().out
    assert convert_cli.COMMAND == "convert" and convert_cli.HELP


def test_full_size_sfm_loftr_end_to_end(parity_dir, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    from onepose_jax.nets.checkpoint import load_model, read_manifest
    from onepose_jax.nets.configs import LOFTR_SFM
    from onepose_jax.nets.convert import to_torch_state_dict

    keys = json.loads((parity_dir / "keys_default.json").read_text())["models"][REF_NAMES["loftr_sfm"]]["keys"]
    sd = _save_layout(torch, tmp_path / "LoFTR_wsize9.ckpt", keys)
    out = tmp_path / "sfm_loftr"
    rc = main(["convert", "--input", str(tmp_path / "LoFTR_wsize9.ckpt"), "--output", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "loftr_sfm" in text and "207 tensors" in text and "11,495,664 parameters" in text and "epoch 7" in text
    meta = read_manifest(out)["metadata"]
    assert meta["model_kind"] == "loftr_sfm" and meta["preset"] == "LOFTR_SFM" and meta["source_epoch"] == 7
    assert len(meta["source_sha256"]) == 64 and len(meta["dropped_keys"]) == 17
    model, config = load_model(out)
    assert config == LOFTR_SFM
    back = to_torch_state_dict(model)
    for k, v in back.items():
        assert np.array_equal(v, sd["matcher." + k].numpy()), k


def test_wrong_kind_reports_every_key(parity_dir, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    keys = json.loads((parity_dir / "keys_default.json").read_text())["models"][REF_NAMES["loftr_outdoor"]]["keys"]
    _save_layout(torch, tmp_path / "outdoor.ckpt", keys, lightning=False)
    rc = main(["convert", "--input", str(tmp_path / "outdoor.ckpt"), "--output", str(tmp_path / "o"),
               "--model", "loftr_sfm"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    assert err.startswith("onepose convert: error: state_dict does not fit LoFTR")
    # the SfM LoFTR has the same backbone and transformers but no fine_preprocess (4 keys)
    assert "unexpected keys (4)" in err and "fine_preprocess.down_proj.weight [128, 256]" in err
    assert not (tmp_path / "o").exists()


def test_bad_inputs_give_one_line_errors(tmp_path, capsys):
    junk = tmp_path / "junk.ckpt"
    junk.write_text("not a checkpoint")
    cases = [
        (["--input", str(tmp_path / "missing.ckpt")], "missing.ckpt: no such file"),
        (["--input", str(junk)], "junk.ckpt: not a PyTorch checkpoint"),
    ]
    for extra, words in cases:
        rc = main(["convert", "--output", str(tmp_path / "out"), *extra])
        err = capsys.readouterr().err
        assert rc == 1 and words in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
    (tmp_path / "exists").mkdir()
    rc = main(["convert", "--input", str(junk), "--output", str(tmp_path / "exists")])
    assert rc == 1 and "already exists" in capsys.readouterr().err


def test_undetectable_kind_and_unknown_preset(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    torch.save({"head.weight": torch.zeros(2, 2)}, tmp_path / "other.pth")
    rc = main(["convert", "--input", str(tmp_path / "other.pth"), "--output", str(tmp_path / "o")])
    assert rc == 1 and "cannot tell the model kind" in capsys.readouterr().err
    rc = main(["convert", "--input", str(tmp_path / "other.pth"), "--output", str(tmp_path / "o"),
               "--model", "matcher", "--preset", "loftr_sfm"])
    err = capsys.readouterr().err  # a preset that does not fit the kind is a command-line error: status 2
    assert rc == 2 and "preset loftr_sfm is a LoFTRConfig, not a MatcherConfig (presets: matcher, matcher_tiny)" in err


def test_kornia_loftr_checkpoint_converts(tmp_path, capsys):
    # A state_dict from a real torch LoFTR implementation (kornia's, same layout as official LoFTR; SPEC 8),
    # saved inside a Lightning-style dict, converts with the model kind detected from its keys.
    torch = pytest.importorskip("torch")
    kornia_feature = pytest.importorskip("kornia.feature")
    from onepose_jax.nets.checkpoint import load_model
    from onepose_jax.nets.configs import LOFTR_OUTDOOR
    from onepose_jax.nets.convert import to_torch_state_dict

    torch.manual_seed(0)
    net = kornia_feature.LoFTR(pretrained=None)
    sd = net.state_dict()
    torch.save({"epoch": 3, "state_dict": {"matcher." + k: v for k, v in sd.items()}}, tmp_path / "outdoor.ckpt")
    rc = main(["convert", "--input", str(tmp_path / "outdoor.ckpt"), "--output", str(tmp_path / "out")])
    text = capsys.readouterr().out
    assert rc == 0 and "loftr_outdoor" in text and "[detected from the keys]" in text, text
    model, config = load_model(tmp_path / "out")
    assert config == LOFTR_OUTDOOR
    back = to_torch_state_dict(model)
    assert set(back) == {k for k in sd if not k.endswith("num_batches_tracked")}
    for k, v in back.items():
        assert np.array_equal(v, sd[k].numpy()), k


@pytest.mark.parametrize("name, kind", [("loftr_small", "loftr_outdoor"), ("sfmloftr_small", "loftr_sfm"),
                                        ("onepose_small", "matcher")])
def test_reduced_fixtures_with_reference_config(parity_dir, tmp_path, capsys, name, kind):
    torch = pytest.importorskip("torch")
    from onepose_jax.nets.checkpoint import load_model
    from onepose_jax.nets.convert import to_torch_state_dict

    z = np.load(parity_dir / f"{name}_weights.npz")
    sd = {k[3:]: z[k] for k in z.files if k.startswith("sd/")}
    torch.save({"state_dict": {"matcher." + k: torch.from_numpy(v) for k, v in sd.items()}}, tmp_path / "w.ckpt")
    (tmp_path / "cfg.json").write_text(json.dumps(json.loads(str(z["meta"]))["config"]))
    args = ["convert", "--input", str(tmp_path / "w.ckpt"), "--output", str(tmp_path / "out"),
            "--reference-config", str(tmp_path / "cfg.json")]
    assert main(args) == 0
    assert f"model   {kind} ->" in capsys.readouterr().out
    model, config = load_model(tmp_path / "out")
    assert config.backbone.block_dims == (32, 48, 64)
    for k, v in to_torch_state_dict(model).items():
        assert np.array_equal(v, sd[k]), k
    # the reference-size preset does not fit these widths: every mis-shaped key is listed
    assert main(["convert", "--input", str(tmp_path / "w.ckpt"), "--output", str(tmp_path / "o2")]) == 1
    err = capsys.readouterr().err
    assert "wrong shape or dtype" in err and "backbone.conv1.weight: expected [128, 1, 7, 7], got [32, 1, 7, 7]" in err


def test_bad_reference_config(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    torch.save({"backbone.x": torch.zeros(1), "loftr_coarse.x": torch.zeros(1), "loftr_fine.x": torch.zeros(1)},
               tmp_path / "w.pth")
    (tmp_path / "cfg.json").write_text(json.dumps({"coarse": {}}))
    rc = main(["convert", "--input", str(tmp_path / "w.pth"), "--output", str(tmp_path / "o"),
               "--reference-config", str(tmp_path / "cfg.json")])
    assert rc == 1 and "cfg.json: not a reference loftr_sfm config" in capsys.readouterr().err
