"""Results data model: success per frame, aggregation (mean of object means vs pooled), files, table."""

import json
import math

import numpy as np
import pytest
from onepose_jax.eval import metrics as M
from onepose_jax.eval import report as R

K_FULL = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
PTS = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (-0.05, 0.05)])
DIAM = float(np.sqrt(3) * 0.1)


def _T(dx=0.0, angle=0.0):
    T = np.eye(4)
    c, s = np.cos(np.deg2rad(angle)), np.sin(np.deg2rad(angle))
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [dx, 0.0, 0.6]
    return T


def _frame(obj, i, T_est, seq=None, **kw):
    return R.evaluate_frame(obj, seq or f"{obj}-2", str(i), _T(), T_est, **kw)


def test_failed_frames_count_as_failures_everywhere():
    frames = [_frame("a", i, _T(), model_points=PTS, diameter_m=DIAM, K_full=K_FULL) for i in range(3)]
    frames.append(
        _frame("a", 3, None, failure="too few matches", model_points=PTS, diameter_m=DIAM, K_full=K_FULL)
    )
    s = R.summarize(frames)
    assert s.failed_per_object == {"a": 1}
    assert s.per_object["a"] == {
        "1cm1deg": 0.75,
        "3cm3deg": 0.75,
        "5cm5deg": 0.75,
        "ADD@0.1d": 0.75,
        "Proj2D@5px": 0.75,
    }
    assert frames[3].failure == "too few matches"
    assert R.evaluate_frame("a", "s", "0", _T(), None).failure == "no pose"


def test_mean_over_objects_differs_from_pooled():
    # object a: 1 frame, right; object b: 3 frames, all 10 degrees off
    frames = [_frame("a", 0, _T())] + [_frame("b", i, _T(angle=10.0)) for i in range(3)]
    s = R.summarize(frames)
    assert s.per_object["a"]["5cm5deg"] == 1.0 and s.per_object["b"]["5cm5deg"] == 0.0
    assert s.mean_over_objects["5cm5deg"] == 0.5  # the reference's headline (SPEC 4)
    assert s.pooled["5cm5deg"] == 0.25
    assert s.frames_per_object == {"a": 1, "b": 3}


def test_thresholds_are_parameters():
    fr = _frame("a", 0, _T(dx=0.02))  # 2 cm off, 0 degrees
    assert R.frame_successes(fr) == {"1cm1deg": 0.0, "3cm3deg": 1.0, "5cm5deg": 1.0}
    th = M.Thresholds(cm_degree=(2.5,))
    assert R.frame_successes(fr, th) == {"2.5cm2.5deg": 1.0}


def test_add_threshold_uses_the_diameter():
    # ADD of a pure translation is its length: 0.099 d passes, 0.101 d fails
    ok = _frame("a", 0, _T(dx=0.099 * DIAM), model_points=PTS, diameter_m=DIAM)
    bad = _frame("a", 1, _T(dx=0.101 * DIAM), model_points=PTS, diameter_m=DIAM)
    assert R.frame_successes(ok)["ADD@0.1d"] == 1.0
    assert R.frame_successes(bad)["ADD@0.1d"] == 0.0
    sym = _frame("a", 2, _T(angle=90.0), model_points=PTS, diameter_m=DIAM, symmetric=True)
    assert R.frame_successes(sym)["ADD-S@0.1d"] == 1.0 and "add_m" not in sym.errors
    with pytest.raises(ValueError, match="no R_err_deg"):
        R.frame_successes(R.FrameResult("a", "s", "0", _T(), _T()))
    with pytest.raises(ValueError, match="no diameter_m"):
        R.frame_successes(_frame("a", 3, _T(), model_points=PTS))


def _sample_frames():
    frames = [
        _frame(
            "a", 0, _T(dx=0.001), model_points=PTS, diameter_m=DIAM, K_full=K_FULL, timings={"match": 0.05}
        ),
        _frame("a", 1, None, failure="PnP failed", model_points=PTS, diameter_m=DIAM, K_full=K_FULL),
        _frame("b", 0, _T(angle=2.0), timings={"match": 0.04, "pnp": 0.01}),
    ]
    return frames


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.object, x.sequence, x.frame, x.failure, x.diameter_m) == (
            y.object,
            y.sequence,
            y.frame,
            y.failure,
            y.diameter_m,
        )
        np.testing.assert_array_equal(x.T_gt, y.T_gt)
        assert (x.T_est is None) == (y.T_est is None)
        if x.T_est is not None:
            np.testing.assert_array_equal(x.T_est, y.T_est)
        assert x.errors == y.errors and x.timings == y.timings


def test_json_round_trip_and_strict_json(tmp_path):
    frames = _sample_frames()
    R.write_json(tmp_path / "r.json", frames)

    def no_constants(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    doc = json.loads((tmp_path / "r.json").read_text(), parse_constant=no_constants)
    assert doc["summary"]["mean_over_objects"] == R.summarize(frames).mean_over_objects
    back = R.read_json(tmp_path / "r.json")
    _assert_same(frames, back)
    assert math.isinf(back[1].errors["R_err_deg"])


def test_csv_round_trip(tmp_path):
    frames = _sample_frames()
    R.write_csv(tmp_path / "r.csv", frames)
    header = (tmp_path / "r.csv").read_text().splitlines()[0].split(",")
    assert header[:6] == ["object", "sequence", "frame", "failed", "failure", "diameter_m"]
    assert "time_pnp" in header and "proj2d_px" in header
    _assert_same(frames, R.read_csv(tmp_path / "r.csv"))


def test_bad_results_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json"):
        R.read_json(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        R.read_json(tmp_path / "bad.json")
    (tmp_path / "bad.csv").write_text("object,sequence\na,b\n")
    with pytest.raises(ValueError, match="bad.csv: malformed row 2"):
        R.read_csv(tmp_path / "bad.csv")
    with pytest.raises(ValueError, match="no frames"):
        R.summarize([])


def test_table_is_fixed_width_and_shows_the_numbers():
    frames = [_frame("a", 0, _T())] + [_frame("bottle_long_name", i, _T(angle=10.0)) for i in range(3)]
    table = R.format_table(R.summarize(frames))
    lines = table.splitlines()
    assert lines[0].split()[:3] == ["object", "frames", "failed"]
    obj_rows = [ln for ln in lines if ln.startswith(("a ", "bottle_long_name"))]
    assert len({len(ln) for ln in obj_rows}) == 1  # columns aligned
    mean_row = next(ln for ln in lines if ln.startswith("mean over objects"))
    pooled_row = next(ln for ln in lines if ln.startswith("pooled frames"))
    assert "50.0%" in mean_row and "25.0%" in pooled_row
    # every row's first percentage starts in the same column as the header's first metric
    col = lines[0].index("1cm1deg") + len("1cm1deg")
    for ln in obj_rows + [mean_row, pooled_row]:
        assert ln[col - 1] == "%"


def test_methods_table_has_one_row_per_method_with_its_mean_over_objects():
    ours = [_frame("a", 0, _T())] + [_frame("b", i, _T(angle=10.0)) for i in range(3)]  # 50 % over objects
    sift = [_frame("a", 0, None, failure="too-few-matches")] + [_frame("b", i, _T()) for i in range(3)]
    lines = R.methods_table({"ours": R.summarize(ours), "sift": R.summarize(sift)}).splitlines()
    assert lines[0].split()[:3] == ["method", "frames", "failed"] and lines[0].split()[-1] == "ms/frame"
    rows = {ln.split()[0]: ln.split() for ln in lines[2:]}
    assert rows["ours"][1:3] == ["4", "0"] and rows["sift"][1:3] == ["4", "1"]
    col = lines[0].split().index("5cm5deg")
    assert rows["ours"][col] == "50.0%" and rows["sift"][col] == "50.0%"
    assert rows["ours"][lines[0].split().index("1cm1deg")] == "50.0%"
    with pytest.raises(ValueError, match="no summaries"):
        R.methods_table({})


def test_write_report_and_command_line(tmp_path, capsys):
    frames = _sample_frames()
    s = R.write_report(tmp_path / "out", frames)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "results.csv",
        "results.json",
        "summary.txt",
    ]
    assert (tmp_path / "out" / "summary.txt").read_text().strip() == R.format_table(s)
    from onepose_jax.cli.main import main

    assert main(["report", str(tmp_path / "out" / "results.csv"), "--cm-degree", "3"]) == 0
    printed = capsys.readouterr().out
    assert "3cm3deg" in printed and "1cm1deg" not in printed
