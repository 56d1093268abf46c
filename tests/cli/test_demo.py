"""`onepose demo` (the README's main job) runs end to end with the shipped weights and writes what it says."""

import json

import pytest
from onepose_jax.cli.main import main


@pytest.mark.slow
def test_demo_writes_pictures_and_figures(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--pairs", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["split"] == "val"  # a held-out object
    for name in ("loftr", "sift"):
        fig = summary["figures"][name]
        assert fig["n_pairs"] == 2 and 0.0 <= fig["precision"] <= 1.0 and fig["matches_per_pair"] >= 0
        assert (out / f"matches_{name}.png").stat().st_size > 1000
    # the rendered capture is a valid OnePose-layout object that the reader accepts
    from onepose_jax.data.onepose import read_object

    obj = read_object(out / "capture" / summary["object"])
    assert len(obj.sequence_dirs) == 2 and len(obj.sequence(0).names) > 0
    printed = capsys.readouterr().out
    assert "loftr" in printed and "sift" in printed
