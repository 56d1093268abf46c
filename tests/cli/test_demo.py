"""`onepose demo` (the README's main job) runs the whole pose pipeline with the shipped weights: render a held-out
object, reconstruct it, estimate the test sequence with ours and SIFT, and write what it says."""

import json

import numpy as np
import pytest
from onepose_jax.cli.main import main


@pytest.mark.slow
def test_demo_reconstructs_estimates_and_writes_pictures(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--preset", "small"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["split"] == "val" and summary["preset"] == "small"  # a held-out object
    assert summary["points"] > 50 and summary["reference_sequence"] != summary["test_sequence"]
    from onepose_jax.data.onepose import read_sequence
    from onepose_jax.eval.report import read_json
    from onepose_jax.sfm.object_model import ObjectModel

    assert ObjectModel.load(out / "models" / summary["object"] / "object_model").num_points == summary["points"]
    test = out / "capture" / summary["object"] / summary["test_sequence"]
    names = list(read_sequence(test).names)
    printed = capsys.readouterr().out
    for method in ("ours", "sift"):
        fig = summary["figures"][method]
        assert fig["frames"] == len(names) == 4 and 0 <= fig["failed"] <= 4
        assert all(0.0 <= v <= 1.0 for v in fig["rates"].values()) and fig["ms_per_frame"] > 0
        # the table's figures are the scored frames of results.json
        frames = read_json(out / method / "results.json")
        assert [fr.frame for fr in frames] == names
        rate = np.mean([not fr.failed and fr.errors["R_err_deg"] < 5 and fr.errors["t_err_cm"] < 5 for fr in frames])
        assert fig["rates"]["5cm5deg"] == pytest.approx(rate)
        row = next(line for line in printed.splitlines() if line.startswith(f"{method} ") and "%" in line)
        assert f"{100 * rate:.1f}%" in row
        sheet = out / "estimate" / summary["object"] / method / "pictures" / f"{summary['object']}__{test.name}.png"
        assert sheet.stat().st_size > 1000
    assert (out / "cm_degree_curve.png").stat().st_size > 1000
    # the shipped weights find the pose of the easiest held-out object in at least one test frame
    assert summary["figures"]["ours"]["rates"]["5cm5deg"] > 0


def test_demo_refuses_an_unknown_object(capsys):
    assert main(["demo", "--object", "teapot"]) == 2
    assert "not a bundled validation object" in capsys.readouterr().err
