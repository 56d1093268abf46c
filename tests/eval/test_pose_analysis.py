"""The failure analysis (eval.pose_analysis): on exact matches mixed with outliers the oracle (PnP on the correct
matches only) and the estimate give the true pose; matches that are all wrong are a miss caused by too few
correct matches; the table sums per object and over objects."""

import numpy as np
import pytest
from onepose_jax.eval.pose_analysis import CAUSES, analyse_sequence, analysis_table, summarize_analysis
from onepose_jax.pose.estimate import EstimateConfig


def _matcher(capture, side, outliers=0.3, all_wrong=False):
    """A per-image matcher that knows the true poses: surface points projected into each query crop in turn,
    a share of them moved to random pixels (all of them with `all_wrong`)."""
    import trimesh
    from onepose_jax.data.crop import resize_map
    from onepose_jax.data.onepose import read_sequence
    from onepose_jax.eval.metrics import sample_surface
    from onepose_jax.ops.geometry import project_points

    seq_dir = sorted(p for p in capture.iterdir() if p.is_dir())[-1]
    seq = read_sequence(seq_dir)
    X = sample_surface(trimesh.load(capture / "model.ply", force="mesh"), 150, seed=0)
    rng = np.random.default_rng(0)
    calls = []
    crop = int(__import__("cv2").imread(str(seq.image_paths[0])).shape[0])

    def match(image):
        i = len(calls)
        calls.append(i)
        K = resize_map(side / crop) @ seq.K_crop[i]
        x = project_points(K, seq.T_cam_obj[i], X)
        bad = np.ones(len(X), bool) if all_wrong else rng.random(len(X)) < outliers
        x[bad] = x[bad] + rng.uniform(20, 60, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
        return X, x

    return match, seq_dir, len(seq.names)


def test_exact_matches_with_outliers_succeed_and_the_oracle_with_them(cereal_capture):
    match, seq_dir, n = _matcher(cereal_capture, 96)
    coarse, _, _ = _matcher(cereal_capture, 96)
    rows = analyse_sequence(match, seq_dir, EstimateConfig(side=96, refine=False), coarse=coarse)
    assert len(rows) == n
    for r in rows:
        assert r["success"]["correct-only"] and r["success"]["estimated"] and r["cause"] is None, r
        assert 0.6 * r["matches"] < r["correct"] < r["matches"] and r["inliers_correct"] > 0.95
    s = summarize_analysis(rows)
    assert s["rates"] == {"estimated": 1.0, "no-refine": 1.0, "correct-only": 1.0, "coarse": 1.0}
    assert sum(s["causes"].values()) == 0 and set(s["causes"]) == set(CAUSES)


def test_all_wrong_matches_are_missed_for_too_few_correct(cereal_capture):
    match, seq_dir, n = _matcher(cereal_capture, 96, all_wrong=True)
    rows = analyse_sequence(match, seq_dir, EstimateConfig(side=96, refine=False))
    assert all(r["correct"] == 0 and r["cause"] == "too-few-correct" for r in rows)
    assert all(not r["success"]["correct-only"] for r in rows) and "coarse" not in rows[0]["success"]
    s = summarize_analysis(rows)
    assert s["causes"]["too-few-correct"] == n and s["rates"]["estimated"] == 0.0
    table = analysis_table({"a": s, "b": s})
    assert table.count("\n") == 4 and "| **mean over objects** | " + str(2 * n) in table
    with pytest.raises(ValueError, match="no objects"):
        analysis_table({})
