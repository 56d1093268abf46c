"""`onepose reconstruct` end to end on a small rendered object: a model whose points lie on the true surface, the
files the docs promise, stages skipped on rerun (a killed run resumes), and bad captures named in one line."""

import functools
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from flax import nnx
from onepose_jax.cli.main import main
from onepose_jax.data.onepose import read_box
from onepose_jax.sfm.object_model import ObjectModel

COMMON = ["--down-ratio", "1", "--covis-num", "3", "--every-neighbour", "--no-progress"]
#: at the fixtures' own 128 px (the default side, the shipped matcher's 256, would resample them)
ARGS = [*COMMON, "--side", "128"]


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    """8 reference views 45 degrees apart of 'cereal' at 128 px (and its rendered depth, to check the points)."""
    from .._captures import render_cereal

    return render_cereal(tmp_path_factory.mktemp("sfm") / "0002-cereal", 1, frames=8, test_frames=2, crop_size=128,
                         full_size=(160, 128))


@pytest.fixture(scope="module")
def reconstructed(small_capture, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "cereal"
    assert main(["reconstruct", str(small_capture), "--out", str(out), *ARGS]) == 0
    return out


def _surface_distance(points, capture):
    """Distance of each point to the nearest point of the rendered depth of the first reference view's
    neighbourhood: every reference frame's depth back-projected into the object frame."""
    from onepose_jax.data.views import RenderedViews
    from onepose_jax.ops.geometry import backproject, invert, transform_points
    from scipy.spatial import cKDTree

    views = RenderedViews([capture])
    surface = []
    for i in range(len(views.sequences[0])):
        v = views.view(0, i, 128)
        ys, xs = np.nonzero(v["depth"] > 0)
        cam = backproject(v["K"], np.stack([xs, ys], 1).astype(np.float64), v["depth"][ys, xs].astype(np.float64))
        surface.append(transform_points(invert(v["T_cam_obj"]), cam))
    return cKDTree(np.concatenate(surface)).query(points)[0]


def test_reconstruct_writes_a_model_on_the_surface(reconstructed, small_capture):
    report = json.loads((reconstructed / "report.json").read_text())
    model = ObjectModel.load(reconstructed / "object_model")
    assert model.num_points == report["points"] > 20
    assert model.desc_coarse.shape == (model.num_points, 96) and model.desc_fine.shape == (model.num_points, 32)
    assert (model.track_lengths >= 2).all()
    assert model.provenance["builder"] == "sfm" and "sha256:" in model.provenance["weights"]
    from onepose_jax.ops.files import read_ply_points

    np.testing.assert_allclose(read_ply_points(reconstructed / "model_refined.ply"), model.points, rtol=0, atol=0)
    assert 0 < len(read_ply_points(reconstructed / "model_coarse.ply"))
    assert (reconstructed / "colmap" / "coarse_work" / "model").is_dir()
    assert set(report["stages"]) >= {"pairs", "coarse", "keypoints", "triangulate", "fine", "depth", "model"}
    # on the true surface: 128 px crops of a ~20 cm object are ~2 mm per pixel; a grid keypoint is off by up to
    # 4 px, so most points lie within a few mm of the surface and hardly any beyond 2 cm (a wrong pose
    # convention, axis swap or depth scale puts them decimetres off)
    d = _surface_distance(model.points, small_capture)
    assert np.median(d) < 0.006 and np.mean(d < 0.02) > 0.9, (np.median(d), np.mean(d < 0.02))



def _as_arkit_capture(seq, folder):
    """A rendered sequence written as a raw ARKit capture (frames/, ARposes.txt, Box.txt, intrinsics.txt), the
    world frame being the object frame: what the OnePose capture app records, here with exact poses."""
    import shutil

    from scipy.spatial.transform import Rotation

    folder.mkdir(parents=True)
    K = seq.K_full[0]
    (folder / "intrinsics.txt").write_text(f"fx: {K[0, 0]}\nfy: {K[1, 1]}\ncx: {K[0, 2]}\ncy: {K[1, 2]}\n")
    corners = read_box(seq.path.parent)
    extents = corners.max(0) - corners.min(0)
    (folder / "Box.txt").write_text(
        "bbox_position_x,bbox_position_y,bbox_position_z,bbox_extent_x,bbox_extent_y,bbox_extent_z,"
        "bbox_orientation_w,bbox_orientation_x,bbox_orientation_y,bbox_orientation_z\n"
        + ",".join(repr(float(v)) for v in [0, 0, 0, *extents, 1, 0, 0, 0]) + "\n")
    lines = ["# timestamp, tx, ty, tz, qw, qx, qy, qz"]
    (folder / "frames").mkdir()
    for k, (T, image) in enumerate(zip(seq.T_cam_obj, seq.full_image_paths, strict=True)):
        T_wc = np.linalg.inv(T)
        x, y, z, w = Rotation.from_matrix(T_wc[:3, :3] @ np.diag([1.0, -1.0, -1.0])).as_quat()  # ARKit camera axes
        lines.append(", ".join(repr(float(v)) for v in [0.1 * k, *T_wc[:3, 3], w, x, y, z]))
        shutil.copy(image, folder / "frames" / f"{k}.png")
    (folder / "ARposes.txt").write_text("\n".join(lines) + "\n")


def test_an_imported_arkit_capture_reconstructs_onto_the_surface(small_capture, tmp_path):
    """The reference's input path for a user's phone capture: ARKit's raw files imported (`data.arkit`), then
    `onepose reconstruct`: the poses come back to the rendered ones and the points lie on the true surface."""
    from onepose_jax.data.arkit import import_arkit
    from onepose_jax.data.onepose import read_object

    seq = read_object(small_capture).sequence(0)
    _as_arkit_capture(seq, tmp_path / "raw" / "cereal-annotate")
    obj = tmp_path / "0002-cereal"
    imported = import_arkit(tmp_path / "raw" / "cereal-annotate", obj / "cereal-1", frames=tmp_path / "raw" /
                            "cereal-annotate" / "frames", crop_size=128)
    assert imported.names == seq.names
    np.testing.assert_allclose(imported.T_cam_obj, seq.T_cam_obj, rtol=0, atol=1e-9)
    np.testing.assert_allclose(read_box(obj), read_box(small_capture), rtol=0, atol=1e-12)
    out = tmp_path / "model"
    assert main(["reconstruct", str(obj), "--out", str(out), *ARGS]) == 0
    model = ObjectModel.load(out / "object_model")
    d = _surface_distance(model.points, small_capture)
    assert model.num_points > 20 and np.median(d) < 0.006 and np.mean(d < 0.02) > 0.9, (model.num_points,
                                                                                      np.median(d))


def test_resized_crops_give_observations_in_the_crop_pixels(small_capture, tmp_path):
    """--side (here by its old name --image-size) matches at another side (here 1.5x); the model's observations stay in `color/` pixels:
    each is its point's reprojection with the crop's own intrin_ba (a missing back-mapping is off by 1.5x)."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.ops.geometry import project_points

    out = tmp_path / "resized"
    assert main(["reconstruct", str(small_capture), "--out", str(out), "--image-size", "192", "--no-refine",
                 *COMMON]) == 0
    model = ObjectModel.load(out / "object_model")
    assert model.num_points > 10 and model.side == model.provenance["config"]["side"] == 192
    seq = read_object(small_capture).sequence(0)
    names = [f"{seq.path.name}/color/{n}.png" for n in seq.names]
    point = model.obs_point()
    for f, frame in enumerate(model.frames):
        rows = model.obs_frame == f
        i = names.index(frame)
        uv = project_points(seq.K_crop[i], seq.T_cam_obj[i], model.points[point[rows]])
        # 0.1 px: the reprojection carries the reference's 1e-4 m in the denominator (0.03 px here)
        np.testing.assert_allclose(model.obs_xy[rows], uv, atol=0.1)
    d = _surface_distance(model.points, small_capture)
    assert np.median(d) < 0.006 and np.mean(d < 0.02) > 0.9, (np.median(d), np.mean(d < 0.02))

def test_a_rerun_skips_finished_stages_and_gives_the_same_model(reconstructed, small_capture, tmp_path, capsys):
    """A killed run leaves its finished stages: here the last two are removed (as a kill during the depth solve
    leaves it) and the rerun redoes only those, to the same model."""
    work = tmp_path / "again"
    shutil.copytree(reconstructed, work)
    (work / "stages" / "depth.npz").unlink()
    shutil.rmtree(work / "object_model")
    assert main(["reconstruct", str(small_capture), "--out", str(work), *ARGS]) == 0
    stages = json.loads((work / "report.json").read_text())["stages"]
    assert all(stages[s]["skipped"] for s in ("pairs", "coarse", "keypoints", "triangulate", "fine"))
    assert not stages["depth"]["skipped"]
    a, b = ObjectModel.load(reconstructed / "object_model"), ObjectModel.load(work / "object_model")
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.desc_coarse, b.desc_coarse)
    np.testing.assert_array_equal(a.track_start, b.track_start)


def test_triangulation_is_the_same_on_every_run(reconstructed, small_capture, tmp_path):
    """COLMAP's verification and triangulator seed from the clock unless told otherwise (the point count then
    varied from run to run on the same matches); `sfm.triangulate` fixes their seeds."""
    from onepose_jax.sfm.reconstruct import ReconstructConfig, read_capture, split_ragged
    from onepose_jax.sfm.triangulate import triangulate

    cap = read_capture(small_capture, ReconstructConfig(down_ratio=1))
    stages = reconstructed / "stages"
    kp, pairs = np.load(stages / "keypoints.npz"), np.load(stages / "pairs.npz")["pairs"]
    before = np.load(stages / "triangulate.npz")
    for run in range(2):
        t = triangulate(tmp_path / str(run), list(cap.names), cap.K, cap.T_cam_obj,
                        (cap.images.shape[2], cap.images.shape[1]), split_ragged(kp["keypoints"], kp["kp_offsets"]),
                        pairs, split_ragged(kp["index_matches"], kp["match_offsets"]))
        np.testing.assert_array_equal(t.points, before["points"])
        np.testing.assert_array_equal(t.obs_kp, before["obs_kp"])


def test_refinement_moves_points_by_subpixel_amounts(reconstructed):
    """The depth solve moves points along their rays by at most a few pixels' worth (the fine window is +-8 px),
    and most tracks converge."""
    with np.load(reconstructed / "stages" / "depth.npz") as z:
        status, cost0, cost = z["status"], z["cost0"], z["cost"]
    with np.load(reconstructed / "stages" / "triangulate.npz") as z:
        coarse = z["points"]
    with np.load(reconstructed / "stages" / "depth.npz") as z:
        refined = z["points"]
    assert np.mean(status == 0) > 0.5
    assert np.median(cost) <= np.median(cost0)  # the solve lowers the reprojection cost to the fine matches
    assert np.median(np.linalg.norm(refined - coarse, axis=1)) < 0.02


def _damage_box(obj):
    np.savetxt(obj / "box3d_corners.txt", np.loadtxt(obj / "box3d_corners.txt") + 10.0)


def _scale_pose(obj):
    seq = sorted(p for p in obj.iterdir() if (p / "color").is_dir())[0]
    f = sorted((seq / "poses_ba").iterdir())[0]
    T = np.loadtxt(f)
    T[:3, :3] *= 1.2
    np.savetxt(f, T)


@pytest.mark.parametrize("case,extra,damage,words", [
    ("too few frames", ["--down-ratio", "8"], None, "needs at least 2"),
    ("no such sequence", ["--sequences", "5"], None, "no sequence 5"),
    ("box holding no point", [], _damage_box, "no point lies in the box"),
    ("non-rigid pose", [], _scale_pose, "poses_ba"),
], ids=lambda v: v if isinstance(v, str) else "")
def test_bad_captures_get_one_line(small_capture, reconstructed, tmp_path, capsys, monkeypatch, case, extra, damage,
                                   words):
    monkeypatch.delenv("ONEPOSE_DEBUG", raising=False)
    cap = tmp_path / "cap"
    shutil.copytree(small_capture, cap)
    if damage is not None:
        damage(cap)
    out = tmp_path / "model"
    if damage is _damage_box:  # the stages before the model are those of the good run: only the box differs
        shutil.copytree(reconstructed, out)
    argv = ["reconstruct", str(cap), "--out", str(out), *ARGS, *extra]
    assert main(argv) == 1, case
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("onepose reconstruct: error: ") and words in lines[0], lines


def test_evaluate_sfm_scores_ours_and_sift_against_the_mesh(small_capture, reconstructed, tmp_path, capsys):
    """`onepose evaluate-sfm` on the reconstructed capture (its finished stages reused): three clouds scored
    against the rendered mesh, SIFT through the same triangulation and filters."""
    out = tmp_path / "eval"
    shutil.copytree(reconstructed, out / small_capture.name)
    assert main(["evaluate-sfm", str(small_capture), "--out", str(out), *ARGS]) == 0
    res = json.loads((out / "sfm_eval.json").read_text())["objects"][small_capture.name]
    assert res["texture"] == "textured"
    for cloud in ("coarse", "refined", "sift"):
        m = res[cloud]
        assert 0 <= m["acc@1mm"] <= m["acc@3mm"] <= m["acc@5mm"] <= 1
        assert 0 <= m["comp@1mm"] <= m["comp@3mm"] <= m["comp@5mm"] <= 1
    assert res["refined"]["num_points"] > 20 and res["sift"]["num_points"] > 0
    assert res["refined"]["acc@5mm"] > 0.5  # on the mesh, as the surface test above finds from depth
    assert "refined" in capsys.readouterr().out
    from onepose_jax.ops.files import read_ply_points

    assert len(read_ply_points(out / small_capture.name / "sift.ply")) == res["sift"]["num_points"]
    picture = cv2.imread(str(out / small_capture.name / "clouds.png"))
    assert picture is not None and picture.shape[1] > 3 * picture.shape[0] // 2  # three panels side by side


@pytest.mark.parametrize("blocked", [False, True])
def test_cached_backbone_coarse_matching_equals_matching_pair_by_pair(small_capture, blocked, monkeypatch):
    """Each image's backbone and coarse tokens (PE, leading self layer) once, pairs batched: the same matches
    as LoFTR's own coarse mode pair by pair; `blocked`: with the matches computed without the confidence
    matrix (`ops.matching.dual_softmax_matches`, which the SfM uses from 2^20 entries per pair on, 256 px)."""
    import jax.numpy as jnp
    from onepose_jax.nets import coarse_head, jitted
    from onepose_jax.nets.pretrained import load_loftr
    from onepose_jax.sfm.features import backbone_maps
    from onepose_jax.sfm.reconstruct import ReconstructConfig, coarse_match_pairs, read_capture

    if blocked:
        monkeypatch.setattr(coarse_head, "BLOCKED_MIN_ENTRIES", 0)
    # programs traced under this size rule, not the process-wide ones built under the default
    monkeypatch.setattr(jitted, "_pure", functools.cache(jitted._pure.__wrapped__))
    cap = read_capture(small_capture, ReconstructConfig(down_ratio=1))
    loftr, _ = load_loftr()
    pairs = np.array([[0, 1], [1, 0], [2, 4], [5, 6], [7, 3]])
    cached = coarse_match_pairs(loftr, backbone_maps(loftr, cap.images, chunk=3), pairs, None, batch=2)
    match = nnx.jit(lambda net, a, b: net.match_coarse_only(a, b))  # one compile for the five pairs
    for (i, j), got in zip(pairs, cached, strict=True):
        m = match(loftr, jnp.asarray(cap.images[i][None, ..., None]), jnp.asarray(cap.images[j][None, ..., None]))
        v = np.asarray(m.valid[0])
        want = np.c_[np.asarray(m.mkpts0_c[0])[v], np.asarray(m.mkpts1_c[0])[v], np.asarray(m.mconf[0])[v]]
        # the same cells matched (the backbone of one image alone or beside another differs only in float32
        # round-off, far below the gap between a match's confidence and the threshold here)
        np.testing.assert_array_equal(got[:, :4], want[:, :4])
        np.testing.assert_allclose(got[:, 4], want[:, 4], rtol=1e-4, atol=1e-6)


def test_refine_from_cached_maps_equals_refine_mode(small_capture):
    """`LoFTR.refine_features` on maps computed per image gives `LoFTR.refine`'s refined keypoints, and
    `LoFTR.refine_stacked` (many pairs' rows at once, the SfM's fine stage) gives refine_features'."""
    import jax.numpy as jnp
    from onepose_jax.nets.loftr import BackboneFeatures
    from onepose_jax.nets.pretrained import load_loftr
    from onepose_jax.sfm.features import backbone_maps
    from onepose_jax.sfm.reconstruct import ReconstructConfig, read_capture

    cap = read_capture(small_capture, ReconstructConfig(down_ratio=1))
    loftr, _ = load_loftr()
    rng = np.random.default_rng(0)
    k0 = jnp.asarray(rng.integers(0, 16, (1, 40, 2)) * 8 + 0.5, jnp.float32)
    k1 = jnp.asarray(np.clip(np.asarray(k0) + rng.integers(-1, 2, (1, 40, 2)) * 8, 0.5, 120.5), jnp.float32)
    a, b = cap.images[2][None, ..., None], cap.images[3][None, ..., None]
    # jitted, as the SfM runs them (eagerly each call would compile every operation on its own)
    refine_features = nnx.jit(lambda net, feats, p0, p1: net.refine_features(feats, p0, p1))
    want = nnx.jit(lambda net, *args: net.refine(*args))(loftr, jnp.asarray(a), jnp.asarray(b), k0, k1)
    c, f = backbone_maps(loftr, cap.images[[2, 3]])
    got = refine_features(loftr, BackboneFeatures(*(jnp.asarray(x) for x in (c[:1], c[1:], f[:1], f[1:]))), k0, k1)
    np.testing.assert_array_equal(np.asarray(got.mkpts0_f), np.asarray(want.mkpts0_f))
    # one image's backbone alone or in a batch of two: float32 round-off only (offsets are in pixels)
    np.testing.assert_allclose(np.asarray(got.mkpts1_f), np.asarray(want.mkpts1_f), rtol=0, atol=1e-3)
    # the SfM's path: rows of two pairs (2 -> 3 and 3 -> 1) in one call on the stack of four images' fine maps;
    # a row refined in the wrong image or at the wrong cell would be off by pixels
    c4, f4 = backbone_maps(loftr, cap.images[:4])
    other = refine_features(loftr, BackboneFeatures(*(jnp.asarray(x) for x in (c4[3:4], c4[1:2], f4[3:4], f4[1:2]))),
                            k1, k0)
    i0, i1 = np.repeat([2, 3], 40).astype(np.int32), np.repeat([3, 1], 40).astype(np.int32)
    grid = c4.shape[1:3]
    stacked = nnx.jit(lambda net, *args: net.refine_stacked(args[0], grid, *args[1:]))(
        loftr, jnp.asarray(f4), jnp.asarray(i0), jnp.concatenate([k0[0], k1[0]]), jnp.asarray(i1),
        jnp.concatenate([k1[0], k0[0]]))
    np.testing.assert_allclose(np.asarray(stacked), np.concatenate([got.mkpts1_f[0], other.mkpts1_f[0]]), rtol=0,
                               atol=1e-3)
    assert np.abs(np.asarray(stacked)[:40] - np.asarray(k1[0])).max() > 0.01  # the rows did move


def test_2d3d_match_quality_of_a_matcher_and_sift_on_the_test_frames(small_capture, reconstructed, tmp_path):
    """eval.match_2d3d.evaluate_objects on the reconstructed object: an (untrained) matcher against our model
    and the SIFT baseline against a SIFT SfM of the same reference images, on the same test frames."""
    from onepose_jax.eval.match_2d3d import evaluate_objects, table
    from onepose_jax.nets.configs import MATCHER_TINY
    from onepose_jax.nets.matcher import OnePosePlusMatcher

    from ..nets._load import numpy_init

    net = numpy_init(OnePosePlusMatcher, MATCHER_TINY, 0)
    res = evaluate_objects([small_capture], [reconstructed / "object_model"], net, tmp_path / "sift",
                           frames=2, thr=0.0)
    name = small_capture.name
    assert set(res["per_frame"]) == {"ours", "sift"} and res["sift_points"][name] >= 0
    for method in ("ours", "sift"):
        rows = res["per_frame"][method]
        assert [r["object"] for r in rows] == [name, name] and rows[0]["class"] == "textured"
        f = res["objects"][method][name]
        assert f == res["classes"][method]["textured"] and f["frames"] == 2
        assert f["correct_per_frame"] == sum(r["correct"] for r in rows) / 2 <= f["matches_per_frame"]
        w = f["within"]  # the breakdown's 3 px share is the precision at 3 px
        assert w["1"] <= w["3"] == pytest.approx(f["precision"]) and w["3"] <= w["8"] <= 1.0
    # threshold 0: the untrained matcher returns its mutual nearest neighbours, some of them
    assert res["objects"]["ours"][name]["matches_per_frame"] > 0
    assert f"| {name} | ours |" in table(res) and "| **textured** | sift |" in table(res)
    assert "| precision@3px |" in table(res) and "within 1 / 3 / 8 px |" in table(res)


REFERENCE_REPO = Path(os.environ.get("ONEPOSE_REFERENCE_REPO", "/tmp/opp"))


@pytest.mark.skipif(not (REFERENCE_REPO / "submodules" / "LoFTR" / "src" / "loftr").is_dir(),
                    reason=f"no OnePose_Plus_Plus checkout with its LoFTR submodule at {REFERENCE_REPO}")
def test_sfm_bench_runs_the_reference_stages_on_the_same_inputs(reconstructed, tmp_path, capsys):
    """`onepose bench sfm`: the reference's SfM LoFTR holding our weights gives our coarse matches on every pair
    and our refined pixels, and its first-order depth optimiser lowers the same cost as our LM solve."""
    pytest.importorskip("torch")
    pytest.importorskip("einops")
    out = tmp_path / "bench.json"
    assert main(["bench", "sfm", "--reference-repo", str(REFERENCE_REPO), "--model", str(reconstructed),
                 "--pairs", "6", "--warmup", "0", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    c, f, d = (res["stages"][k] for k in ("coarse", "fine", "depth"))
    assert c["agreement"]["pairs"] == 6 and c["agreement"]["pairs_identical"] == 6
    assert c["agreement"]["matches_common"] == c["agreement"]["matches_torch"] > 0
    # the same window and expectation on the same maps: float32 round-off of pixel coordinates
    assert f["observations"] > 0 and f["agreement"]["max_px"] < 1e-3
    a = d["agreement"]
    assert a["cost_ours"] < a["cost_start"] and a["cost_torch"] < a["cost_start"]
    # LM converges per track; Adam's 1000 steps on all depths at once end at most a little above (or on) it
    assert a["cost_ours"] <= a["cost_torch"] * (1 + 1e-3)
    assert res["total"]["ours_s"] == pytest.approx(sum(s["ours_s"] for s in res["stages"].values()))
    assert "| **total** |" in capsys.readouterr().out
