"""Pose estimation (pose.estimate, `onepose estimate`): with exact matches the poses of a rendered test
sequence come back (so the crops' K, PnP, the refinement, the pose files and the scoring fit together);
failures are recorded; the command writes and scores poses with a matcher checkpoint and the SIFT baseline;
the queries are matched at the object model's side, which the default commands carry from reconstruct to
estimate."""

import json
from pathlib import Path

import numpy as np
import pytest
from onepose_jax.eval.pose_eval import score_records
from onepose_jax.pose.estimate import (
    EstimateConfig,
    FrameRecord,
    estimate_sequence,
    read_estimates,
    write_estimates,
)


def _exact_matcher(seq_dir, size, noise=0.0):
    """A Matcher2D3D that knows the true poses: surface points projected into each query crop in turn."""
    import trimesh
    from onepose_jax.data.crop import resize_map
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
        K = resize_map(r) @ seq.K_crop[i]
        return X, project_points(K, seq.T_cam_obj[i], X) + rng.normal(scale=noise, size=(len(X), 2))

    return match


@pytest.mark.parametrize("refine", [False, True])
def test_exact_matches_give_the_true_poses(capture, tmp_path, refine):
    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]  # the test sequence
    cfg = EstimateConfig(side=192, refine=refine)
    records = estimate_sequence(_exact_matcher(seq, 192, noise=0.3), seq, cfg, warmup=False)  # one call a frame
    assert len(records) == 3 and all(r.status == "ok" for r in records)
    assert all(r.inliers > 0.9 * r.matches for r in records) and ("refine" in records[0].seconds) == refine
    frames = score_records(records, seq)
    for fr in frames:
        assert fr.errors["R_err_deg"] < 0.3 and fr.errors["t_err_cm"] < 0.3, fr.errors
        assert fr.errors["add_m"] < 0.02 * fr.diameter_m and fr.errors["proj2d_px"] < 1.0
    folder = write_estimates(tmp_path, seq.name, records)
    for r in records:
        T = np.loadtxt(folder / "poses" / f"{r.frame}.txt")
        np.testing.assert_allclose(T, r.T_cam_obj, rtol=1e-9, atol=1e-9)
    assert json.loads((folder / "estimates.json").read_text()) == [r.to_json() for r in records]
    back = read_estimates(folder)
    assert [r.to_json() for r in back] == [r.to_json() for r in records] and all(isinstance(r, FrameRecord) for r in back)


def test_the_refinement_never_raises_the_inliers_error(monkeypatch):
    """Over noisy scenes with outliers the kept pose's inlier error is at most PnP's; and where the solve ends
    worse (forced here), PnP's pose is kept and the record says so."""
    from onepose_jax.ops.geometry import project_points
    from onepose_jax.pose import estimate as E

    K = np.array([[300.0, 0, 127.5], [0, 300.0, 127.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    cfg = EstimateConfig(side=256)
    for seed in range(6):
        X = rng.uniform(-0.1, 0.1, (60, 3))
        T = np.eye(4)
        T[:3, 3] = [0.01 * seed, 0.0, 0.6]
        x = project_points(K, T, X) + rng.normal(scale=1.5, size=(60, 2))
        x[:15] = rng.uniform(0, 255, (15, 2))
        rec = E.solve_frame("f", X, x, K, cfg, 0.0)
        assert rec.status == "ok", rec.status
        err = rec.error_px
        assert err["refined"] <= err["pnp"] + 1e-12 and err["kept"] == "refined"
    monkeypatch.setattr(E, "refine_padded", lambda T0, X, x, K, config=None: (T0 + _shift(), 0))
    rec = E.solve_frame("f", X, x, K, cfg, 0.0)
    assert rec.error_px["kept"] == "pnp" and rec.error_px["refined"] > rec.error_px["pnp"]
    from onepose_jax.ops.pnp import ransac_pnp

    np.testing.assert_array_equal(rec.T_cam_obj, ransac_pnp(X, x, K, cfg.pnp).T_cam_obj)


def _shift():
    S = np.zeros((4, 4))
    S[0, 3] = 0.02  # 2 cm off: a worse pose
    return S


def test_too_few_matches_are_recorded_failures(capture):
    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]
    records = estimate_sequence(lambda image: (np.zeros((3, 3)), np.zeros((3, 2))), seq, EstimateConfig(side=128))
    assert [r.status for r in records] == ["too-few-matches"] * 3 and all(r.T_cam_obj is None for r in records)
    frames = score_records(records, seq)
    assert all(fr.failed and fr.failure == "too-few-matches" for fr in frames)


@pytest.fixture(scope="module")
def model_dir(capture, tmp_path_factory):
    """A coarse object model of the capture's reference sequence (`onepose reconstruct`)."""
    from onepose_jax.cli.main import main

    out = tmp_path_factory.mktemp("model")
    assert main(["reconstruct", str(capture), "--out", str(out), "--down-ratio", "1", "--covis-num", "3",
                 "--every-neighbour", "--no-refine", "--no-progress", "--side", "128"]) == 0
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
    from onepose_jax.nets.pretrained import load_matcher
    from onepose_jax.pose.matchers import matcher_2d3d
    from onepose_jax.pose.query import query_views
    from onepose_jax.sfm.object_model import ObjectModel

    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]
    net, _ = load_matcher()
    match = matcher_2d3d(net, ObjectModel.load(model_dir / "object_model"), thr=0.05, max_batch=4)
    images = np.stack([v.image for v in query_views(seq, 128)])
    batched = match.batch(images)
    assert len(batched) == len(images) == 3
    found = 0
    for image, (pts_b, pix_b) in zip(images, batched, strict=True):
        pts_1, pix_1 = match(image)
        np.testing.assert_array_equal(pts_b, pts_1)  # the same points, in the same order
        np.testing.assert_allclose(pix_b, pix_1, atol=1e-3)
        found += len(pts_1)
    assert found > 0  # the comparison is over real matches
    one = estimate_sequence(match, seq, EstimateConfig(side=128, batch=1))
    many = estimate_sequence(match, seq, EstimateConfig(side=128, batch=4))
    compared = 0
    for a, b in zip(one, many, strict=True):
        assert (a.frame, a.status, a.matches) == (b.frame, b.status, b.matches)
        err_a, err_b = ((r.error_px or {}).get("pnp") for r in (a, b))
        same = a.inliers == b.inliers and err_a is not None and err_b is not None and \
            abs(err_a - err_b) <= 1e-3 * max(1.0, err_a)
        if a.T_cam_obj is not None and same:
            np.testing.assert_allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-3)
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
    assert main(["estimate", str(model_out), str(seq), "--out", str(out), "--weights", str(weights),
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


def test_a_model_knows_its_side_and_its_capture(capture, model_dir, tmp_path):
    """The model records the side it was built at and its capture (absolute path and fingerprint); the capture
    is found again from any directory, and a folder at that path holding other reference images is refused."""
    import shutil

    import cv2
    from onepose_jax.sfm.object_model import ObjectModel, ObjectModelError, reference_capture

    model = ObjectModel.load(model_dir / "object_model")
    assert model.side == 128 and Path(model.provenance["capture"]).is_absolute()
    assert model.provenance["backbone"]["__dataclass__"].endswith("BackboneConfig")
    assert reference_capture(model) == capture.resolve()
    other = tmp_path / capture.name
    shutil.copytree(capture, other)
    assert reference_capture(model, other) == other  # the same images elsewhere: accepted
    first = other / model.frames[0]
    cv2.imwrite(str(first), 255 - cv2.imread(str(first)))
    with pytest.raises(ObjectModelError, match="not the capture this object model was built from"):
        reference_capture(model, other)


def test_a_query_side_other_than_the_models_is_refused(capture):
    from onepose_jax.pose.matchers import as_matcher_2d3d, resolve_side

    assert resolve_side(256, None) == 256 and resolve_side(None, 128) == 128 and resolve_side(256, 256) == 256
    with pytest.raises(ValueError, match="query side 512 is not the object model's side 256"):
        resolve_side(256, 512)
    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]
    match = as_matcher_2d3d(lambda image: (np.zeros((0, 3)), np.zeros((0, 2))), side=128)
    assert len(estimate_sequence(match, seq, EstimateConfig())) == 3  # the matcher's side is taken
    with pytest.raises(ValueError, match="query side 192 is not the object model's side 128"):
        estimate_sequence(match, seq, EstimateConfig(side=192))


def test_two_sequences_of_one_key_are_refused(capture, tmp_path):
    import shutil

    from onepose_jax.eval.pose_eval import sequence_keys

    seq = sorted(p for p in capture.iterdir() if p.is_dir())[-1]
    twin = tmp_path / capture.name / seq.name
    shutil.copytree(seq, twin)
    assert len(sequence_keys([seq, tmp_path / "x" / seq.name])) == 2
    with pytest.raises(ValueError, match="named twice"):
        sequence_keys([seq, seq])
    with pytest.raises(ValueError, match="the same object/sequence name"):
        sequence_keys([seq, twin])


@pytest.fixture(scope="module")
def capture_512(tmp_path_factory):
    """The cereal rendered with 512 px crops (the OnePose layout's own size): 6 reference and 3 test frames."""
    from .._captures import render_cereal

    return render_cereal(tmp_path_factory.mktemp("est512") / "0002-cereal-textured", 2, frames=6, test_frames=3,
                         crop_size=512, full_size=(320, 256))


@pytest.mark.slow
def test_the_default_commands_match_at_the_models_side(capture_512, tmp_path, capsys):
    """On 512 px crops, `reconstruct` then `estimate` with their defaults give the model, and then the poses, of
    the run told the matched side (256, the shipped matcher's) at both steps; a query side other than the
    model's is refused with one line that names both."""
    from onepose_jax.cli.main import main
    from onepose_jax.nets.pretrained import trained_side
    from onepose_jax.sfm.object_model import ObjectModel

    seq = sorted(p for p in capture_512.iterdir() if p.is_dir())[-1]
    common = ["--down-ratio", "1", "--covis-num", "3", "--every-neighbour", "--no-refine", "--no-progress"]
    assert main(["reconstruct", str(capture_512), "--out", str(tmp_path / "a"), *common]) == 0
    assert main(["reconstruct", str(capture_512), "--out", str(tmp_path / "b"), *common, "--side", "256"]) == 0
    a, b = (ObjectModel.load(tmp_path / m / "object_model") for m in "ab")
    assert a.side == b.side == trained_side() == 256
    for k in ("points", "desc_coarse", "desc_fine", "obs_xy"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert main(["estimate", str(tmp_path / "a"), str(seq), "--out", str(tmp_path / "ea"), "--no-pictures"]) == 0
    assert main(["estimate", str(tmp_path / "b"), str(seq), "--out", str(tmp_path / "eb"), "--side", "256",
                 "--no-pictures"]) == 0
    ra, rb = (read_estimates(tmp_path / e / seq.name) for e in ("ea", "eb"))
    assert sum(r.matches for r in ra) > 0  # real matches, not three empty frames
    for x, y in zip(ra, rb, strict=True):
        assert (x.frame, x.status, x.matches, x.inliers) == (y.frame, y.status, y.matches, y.inliers)
        assert (x.T_cam_obj is None) == (y.T_cam_obj is None)
        if x.T_cam_obj is not None:
            np.testing.assert_array_equal(x.T_cam_obj, y.T_cam_obj)
    capsys.readouterr()
    assert main(["estimate", str(tmp_path / "a"), str(seq), "--out", str(tmp_path / "ec"), "--size", "512"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "512" in err[0] and "side 256" in err[0], err
    assert not (tmp_path / "ec").exists()  # refused before any work


def test_the_refinement_compiles_once_per_config():
    """Every frame reuses one jitted solve per refinement config (a fresh program per frame costs a second)."""
    from onepose_jax.ops.pnp import RefineConfig
    from onepose_jax.pose import estimate as E

    assert E._refine_program(RefineConfig()) is E._refine_program(RefineConfig())
    assert E._refine_program(RefineConfig(max_steps=5)) is not E._refine_program(RefineConfig())


def test_lifting_maps_a_reference_pixel_to_its_tracks_point(model_dir):
    """Every observation of the model, at the model's side, lifts to its own point (or to a point observed at
    the same pixel of that view); a pixel far from every observation lifts to none."""
    from onepose_jax.data.crop import resize_map
    from onepose_jax.pose.lifted import ReferenceViews
    from onepose_jax.sfm.object_model import ObjectModel

    model = ObjectModel.load(model_dir / "object_model")
    views = ReferenceViews(model)
    assert len(views) == len(model.frames) and views.images.shape[1:] == (128, 128)
    obs_point = model.obs_point()
    r = 128 / 128
    for f in range(len(views)):
        rows = model.obs_frame == f
        xy = model.obs_xy[rows] @ resize_map(r)[:2, :2].T + resize_map(r)[:2, 2]
        got = views.lift(f, xy, 0.5)
        same = [set(obs_point[rows][np.all(model.obs_xy[rows] == model.obs_xy[rows][i], axis=1)])
                for i in range(rows.sum())]
        assert all(g in s for g, s in zip(got.tolist(), same, strict=True))
    assert (views.lift(0, np.array([[-50.0, -50.0]]), 2.0) == -1).all()
    near = views.nearest(views.T_cam_obj[2], 2)
    assert near[0] == 2 and len(near) == 2 and len(views.nearest(None, 3)) == 3


@pytest.mark.slow
def test_lifted_loftr_matches_fit_the_reference_pose(capture, model_dir):
    """A reference image as its own query: LoFTR against the nearest view (itself) lifts about every observation
    of that view to its point, and the lifted points project near their query pixels under the view's pose."""
    from onepose_jax.eval.match_2d3d import reprojection_errors
    from onepose_jax.nets.pretrained import load_loftr
    from onepose_jax.pose.lifted import LiftConfig, LoftrLifter
    from onepose_jax.sfm.object_model import ObjectModel

    model = ObjectModel.load(model_dir / "object_model")
    from onepose_jax.data.onepose import read_sequence

    lifter = LoftrLifter(load_loftr()[0], model, LiftConfig(views=1, radius_px=4.0))
    seq = read_sequence(capture / model.frames[0].split("/")[0])
    pts, pix = lifter(lifter.views.images[0], lifter.views.T_cam_obj[0])
    assert len(pts) >= 0.8 * (model.obs_frame == 0).sum() > 0
    err = reprojection_errors(pts, pix, seq.K_crop[0], lifter.views.T_cam_obj[0])
    assert np.median(err) < 3.0, np.median(err)
