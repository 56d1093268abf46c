"""Pose estimation (eval.estimate, `onepose estimate`): with exact matches the poses of a rendered test
sequence come back (so the crops' K, PnP, the refinement, the pose files and the scoring fit together);
failures are recorded; the command writes and scores poses with a matcher checkpoint and the SIFT baseline."""

import json

import numpy as np
import pytest
from onepose_jax.eval.estimate import EstimateConfig, estimate_sequence, frame_results, write_estimates


def _exact_matcher(seq_dir, size, noise=0.0):
    """A Matcher2D3D that knows the true poses: surface points projected into each query crop in turn."""
    import trimesh
    from onepose_jax.data.onepose import read_sequence
    from onepose_jax.eval.metrics import sample_surface
    from onepose_jax.ops.geometry import project_points

    seq = read_sequence(seq_dir)
    X = sample_surface(trimesh.load(seq_dir.parent / "model.ply", force="mesh"), 200, seed=0)
    rng = np.random.default_rng(0)
    calls = []

    def match(image):
        i = len(calls)
        calls.append(i)
        r = size / 128  # the crops are 128 px
        K = np.array([[r, 0, (r - 1) / 2], [0, r, (r - 1) / 2], [0, 0, 1]]) @ seq.K_crop[i]
        return X, project_points(K, seq.T_cam_obj[i], X) + rng.normal(scale=noise, size=(len(X), 2))

    return match


@pytest.mark.parametrize("refine", [False, True])
def test_exact_matches_give_the_true_poses(capture, tmp_path, refine):
    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]  # the test sequence
    cfg = EstimateConfig(size=192, refine=refine)
    records = estimate_sequence(_exact_matcher(seq, 192, noise=0.3), seq, cfg)
    assert len(records) == 3 and all(r["status"] == "ok" for r in records)
    assert all(r["inliers"] > 0.9 * r["matches"] for r in records) and ("refine" in records[0]["seconds"]) == refine
    frames = frame_results(records, seq)
    for fr in frames:
        assert fr.errors["R_err_deg"] < 0.3 and fr.errors["t_err_cm"] < 0.3, fr.errors
        assert fr.errors["add_m"] < 0.02 * fr.diameter_m and fr.errors["proj2d_px"] < 1.0
    folder = write_estimates(tmp_path, seq.name, records)
    for r in records:
        T = np.loadtxt(folder / "poses" / f"{r['frame']}.txt")
        np.testing.assert_allclose(T, r["T_cam_obj"], rtol=1e-9, atol=1e-9)
    assert json.loads((folder / "estimates.json").read_text()) == records


def test_the_refinement_never_raises_the_inliers_error(monkeypatch):
    """Over noisy scenes with outliers the kept pose's inlier error is at most PnP's; and where the solve ends
    worse (forced here), PnP's pose is kept and the record says so."""
    from onepose_jax.eval import estimate as E
    from onepose_jax.ops.geometry import project_points

    K = np.array([[300.0, 0, 127.5], [0, 300.0, 127.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    cfg = EstimateConfig(size=256)
    for seed in range(6):
        X = rng.uniform(-0.1, 0.1, (60, 3))
        T = np.eye(4)
        T[:3, 3] = [0.01 * seed, 0.0, 0.6]
        x = project_points(K, T, X) + rng.normal(scale=1.5, size=(60, 2))
        x[:15] = rng.uniform(0, 255, (15, 2))
        rec = E._solve(X, x, K, cfg, 0.0)
        assert rec["status"] == "ok", rec["status"]
        err = rec["error_px"]
        assert err["refined"] <= err["pnp"] + 1e-12 and err["kept"] == "refined"
    monkeypatch.setattr(E, "refine_padded", lambda T0, X, x, K, config=None: (T0 + _shift(), 0))
    rec = E._solve(X, x, K, cfg, 0.0)
    assert rec["error_px"]["kept"] == "pnp" and rec["error_px"]["refined"] > rec["error_px"]["pnp"]
    from onepose_jax.ops.pnp import ransac_pnp

    np.testing.assert_array_equal(rec["T_cam_obj"], ransac_pnp(X, x, K, cfg.pnp).T_cam_obj)


def _shift():
    S = np.zeros((4, 4))
    S[0, 3] = 0.02  # 2 cm off: a worse pose
    return S


def test_too_few_matches_are_recorded_failures(capture):
    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]
    records = estimate_sequence(lambda image: (np.zeros((3, 3)), np.zeros((3, 2))), seq, EstimateConfig(size=128))
    assert [r["status"] for r in records] == ["too-few-matches"] * 3 and all(r["T_cam_obj"] is None for r in records)
    frames = frame_results(records, seq)
    assert all(fr.failed and fr.failure == "too-few-matches" for fr in frames)


@pytest.fixture(scope="module")
def model_dir(capture, tmp_path_factory):
    """A coarse object model of the capture's reference sequence (`onepose reconstruct`)."""
    from onepose_jax.cli.main import main

    out = tmp_path_factory.mktemp("model")
    assert main(["reconstruct", str(capture), "--out", str(out), "--down-ratio", "1", "--covis-num", "3",
                 "--every-neighbour", "--no-refine", "--no-progress"]) == 0
    return out


@pytest.mark.slow
def test_batched_frames_match_as_each_frame_alone(capture, model_dir):
    """The shipped matcher on the test frames in one padded batch (3 frames -> a batch of 4) gives each frame
    the matches it gets alone (to float round-off in the pixels), and the poses that follow are the same where
    PnP reached the same consensus. The pixels agree to 1e-3 px, so a match within that of the 3.3 px inlier
    threshold may flip, and with 10 or 11 inliers one point moves a pose by degrees: poses are compared where
    the consensus is the same: equal inlier counts and equal RMS inlier errors under PnP's pose (two consensus
    sets of one size from other hypotheses have other errors; a frame given another frame's matches fails the
    exact match-count check)."""
    from onepose_jax.eval.estimate import query_views
    from onepose_jax.eval.match_2d3d import matcher_2d3d
    from onepose_jax.nets.pretrained import load_matcher
    from onepose_jax.sfm.object_model import ObjectModel

    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]
    net, _ = load_matcher()
    match = matcher_2d3d(net, ObjectModel.load(model_dir / "object_model"), thr=0.05, max_batch=4)
    images = np.stack([v[1] for v in query_views(seq, 128)])
    batched = match.batch(images)
    assert len(batched) == len(images) == 3
    found = 0
    for image, (pts_b, pix_b) in zip(images, batched, strict=True):
        pts_1, pix_1 = match(image)
        np.testing.assert_array_equal(pts_b, pts_1)  # the same points, in the same order
        np.testing.assert_allclose(pix_b, pix_1, atol=1e-3)
        found += len(pts_1)
    assert found > 0  # the comparison is over real matches
    one = estimate_sequence(match, seq, EstimateConfig(size=128, batch=1))
    many = estimate_sequence(match, seq, EstimateConfig(size=128, batch=4))
    compared = 0
    for a, b in zip(one, many, strict=True):
        assert (a["frame"], a["status"], a["matches"]) == (b["frame"], b["status"], b["matches"])
        err_a, err_b = (r.get("error_px", {}).get("pnp") for r in (a, b))
        same = a["inliers"] == b["inliers"] and err_a is not None and err_b is not None and \
            abs(err_a - err_b) <= 1e-3 * max(1.0, err_a)
        if a["T_cam_obj"] is not None and same:
            np.testing.assert_allclose(a["T_cam_obj"], b["T_cam_obj"], atol=1e-3)
            compared += 1
    assert compared > 0  # the pose comparison ran on at least one frame


@pytest.mark.slow
def test_the_command_estimates_and_scores_with_a_checkpoint_and_sift(capture, model_dir, tmp_path, capsys):
    from onepose_jax.cli.main import main
    from onepose_jax.nets.checkpoint import save_model
    from onepose_jax.nets.configs import MATCHER_TINY
    from onepose_jax.nets.matcher import OnePosePlusMatcher

    from ..nets._load import numpy_init

    model_out = model_dir
    weights = tmp_path / "matcher"
    save_model(weights, numpy_init(OnePosePlusMatcher, MATCHER_TINY), MATCHER_TINY)
    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]
    out = tmp_path / "est"
    assert main(["estimate", str(model_out), str(seq), "--out", str(out), "--weights", str(weights), "--size", "128",
                 "--thr", "0", "--baseline", "sift"]) == 0
    text = capsys.readouterr().out
    for method in ("ours", "sift"):
        assert f"{method}: " in text and (out / method / "results.json").is_file()
        assert (out / method / "summary.txt").read_text().count(capture.name) == 1
        recs = json.loads((out / method / seq.name / "estimates.json").read_text())
        assert len(recs) == 3 and {r["status"] for r in recs} <= {"ok", "too-few-matches", "no-solution"}
        solved = [r for r in recs if r["T_cam_obj"] is not None]
        assert len(list((out / method / seq.name / "poses").iterdir())) == len(solved)
        assert (out / method / "pictures" / f"{capture.name}__{seq.name}.png").stat().st_size > 1000
    assert (out / "cm_degree_curve.png").stat().st_size > 1000
