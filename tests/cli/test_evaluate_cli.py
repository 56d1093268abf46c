"""`onepose evaluate`: every matcher on the same pairs, per-object / per-texture breakdown, strict JSON report."""

import json
import math

import pytest
from onepose_jax.cli.main import main
from onepose_jax.eval import match_quality as mq


def _rec(name, n, correct, pose=None):
    r = {"name": name, "n_matches": n, "n_correct": correct, "n_unverifiable": 0, "seconds": 0.0,
         "precision": correct / n if n else 0.0, "n_correct_strict": 0, "precision_strict": 0.0}
    if pose is not None:
        r["pose_err_deg"] = pose
    return r


def test_breakdown_groups_by_object_and_texture_class():
    recs = [_rec("0001-a-textured/a-1:0-1:crop-crop", 10, 9, 1.0),
            _rec("0001-a-textured/a-2:3-4:crop-crop", 10, 5, 30.0),
            _rec("0002-b-lowtexture/b-1:0-2:crop-crop", 4, 1, math.inf)]
    classes = {"0001-a-textured": "textured", "0002-b-lowtexture": "low-texture"}
    b = mq.breakdown(recs, classes)
    a = b["objects"]["0001-a-textured"]
    assert a["n_pairs"] == 2 and a["precision"] == pytest.approx(0.7) and a["matches_per_pair"] == 10
    assert b["classes"]["low-texture"]["precision"] == pytest.approx(0.25)
    assert b["classes"]["textured"] == a  # one object per class here: the class is that object
    # pose AUC of errors 1 and 30 deg (recall 0 -> 0.5 linearly on [0, 1], then 0.5 up to 5):
    # (0.25 + 0.5 * 4) / 5
    assert a["auc@5"] == pytest.approx(0.45)
    with pytest.raises(KeyError, match="0002-b-lowtexture"):
        mq.breakdown(recs, {"0001-a-textured": "textured"})


def test_texture_classes_read_render_json(cereal_capture, tmp_path):
    assert mq.texture_classes([cereal_capture]) == {cereal_capture.name: "textured"}
    with pytest.raises(FileNotFoundError, match="render.json"):
        mq.texture_classes([tmp_path])


def test_evaluate_cli_report(cereal_capture, tmp_path, capsys):
    out = tmp_path / "ev"
    argv = ["evaluate", "--captures", str(cereal_capture), "--rendered", "3", "--homography", "2", "--no-stereo",
            "--size", "64", "--thr", "0.2", "0.6", "--pictures", "--out", str(out)]
    assert main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    assert set(report["results"]) == {"loftr@0.2", "loftr@0.6", "sift"}
    for m, per_set in report["results"].items():
        assert per_set["rendered"]["n_pairs"] == 3 and per_set["homography"]["n_pairs"] == 2
        assert "stereo" not in per_set
        # the breakdown covers the same records as the set figures
        assert report["breakdown"][m]["objects"][cereal_capture.name] == per_set["rendered"]
    # a higher coarse threshold keeps a subset of the matches
    hi, lo = report["results"]["loftr@0.6"], report["results"]["loftr@0.2"]
    assert hi["rendered"]["matches_per_pair"] <= lo["rendered"]["matches_per_pair"]
    for m in report["results"]:
        assert (out / "pictures" / f"{m}_{cereal_capture.name}.png").stat().st_size > 1000
    printed = capsys.readouterr().out
    assert "rendered/textured" in printed and "sift" in printed


def test_evaluate_cli_rejects_bad_input(tmp_path, capsys):
    assert main(["evaluate", "--size", "60", "--out", str(tmp_path)]) == 2
    assert "multiple of 8" in capsys.readouterr().err
    assert main(["evaluate", "--captures", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    assert "no render.json" in capsys.readouterr().err
