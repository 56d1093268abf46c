"""Pictures: box edges at the right pixels, match colours, PLY round trip through trimesh, PNG files."""

import cv2
import numpy as np
import pytest
import trimesh
from onepose_jax.eval import pictures as P
from onepose_jax.eval import report as R

F, C = 200.0, 100.0
K = np.array([[F, 0.0, C], [0.0, F, C], [0.0, 0.0, 1.0]])
CORNERS = P.box_corners([0.4, 0.4, 0.4])


def _T(dx=0.0, z=1.0):
    T = np.eye(4)
    T[:3, 3] = [dx, 0.0, z]
    return T


def test_corner_order_and_edges_follow_the_reference_file():
    # get_bbox3d: 0 (-,-,-) 1 (+,-,-) 2 (+,-,+) 3 (-,-,+), then 4..7 with +y
    signs = np.sign(CORNERS).astype(int)
    assert signs[:4].tolist() == [[-1, -1, -1], [1, -1, -1], [1, -1, 1], [-1, -1, 1]]
    np.testing.assert_array_equal(signs[4:], signs[:4] * [1, -1, 1])
    # 12 distinct edges, each joining corners that differ in exactly one coordinate, 3 per corner
    assert len({tuple(sorted(e)) for e in P.BOX_EDGES.tolist()}) == 12
    for i, j in P.BOX_EDGES:
        assert np.sum(signs[i] != signs[j]) == 1
    assert np.bincount(P.BOX_EDGES.ravel()).tolist() == [3] * 8


def _u(x, z):
    return int(round(F * x / z + C))


def test_gt_box_green_and_estimate_blue_on_their_edges():
    img = np.zeros((200, 200), np.uint8)
    out = P.draw_pose_frame(img, CORNERS, K, _T(), _T(dx=0.1))
    assert out.shape == (200, 200, 3) and out.dtype == np.uint8
    # vertical edge 0-4 (x = -0.2, z = 0.8 in the camera) crosses the middle row at u = F*x/z + C
    assert tuple(out[100, _u(-0.2, 0.8)]) == P.GT_COLOR
    assert tuple(out[100, _u(-0.1, 0.8)]) == P.EST_COLOR  # same edge of the box shifted 0.1 m
    assert tuple(out[100, _u(-0.2, 1.2)]) == P.GT_COLOR  # back edge 3-7
    assert tuple(out[100, C.__int__()]) == (0, 0, 0)  # box interior stays untouched
    failed = P.draw_pose_frame(img, CORNERS, K, _T(), None)
    assert tuple(failed[100, _u(-0.1, 0.8)]) == (0, 0, 0)
    assert tuple(failed[100, _u(-0.2, 0.8)]) == P.GT_COLOR


def test_boxes_behind_or_far_off_do_not_crash():
    img = np.zeros((50, 60, 3), np.uint8)
    assert P.draw_pose_frame(img, CORNERS, K, _T(z=-2.0), None).max() == 0  # behind the camera: nothing
    out = P.draw_pose_frame(img, CORNERS, K, _T(z=0.2001), _T(dx=1e4))  # corners projected very far away
    assert out.shape == (50, 60, 3)
    with pytest.raises(ValueError, match=r"\[8, 3\]"):
        P.draw_pose_frame(img, CORNERS[:4], K, _T(), None)


def test_matches_2d2d_side_by_side_coloured_by_correctness():
    a, b = np.zeros((40, 50), np.uint8), np.zeros((30, 70), np.uint8)
    k0 = np.array([[5.0, 10.0], [5.0, 25.0]])
    k1 = np.array([[60.0, 10.0], [60.0, 25.0]])
    out = P.draw_matches_2d2d(a, b, k0, k1, correct=[True, False])
    assert out.shape == (40, 120, 3)
    # halfway across each horizontal line (antialiased lines on black keep the hue, not full intensity)
    g_line, r_line = out[10, 60].astype(int), out[25, 60].astype(int)
    assert g_line[1] > 200 and g_line[0] == g_line[2] == 0
    assert r_line[0] > 200 and r_line[1] == r_line[2] == 0
    by_conf = P.draw_matches_2d2d(a, b, k0, k1, confidence=[1.0, 0.0])
    hi, lo = by_conf[10, 60].astype(int), by_conf[25, 60].astype(int)
    assert hi[0] > hi[2] and lo[2] > lo[0]  # jet: high confidence red end, low blue end
    with pytest.raises(ValueError, match="confidence has 1 entries for 2"):
        P.draw_matches_2d2d(a, b, k0, k1, confidence=[1.0])


def test_matches_2d3d_colour_by_reprojection_error():
    img = np.zeros((200, 200), np.uint8)
    pts3d = np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.0]])
    exact = np.array([[C, C], [C + 20.0, C + 20.0]])  # their projections with _T()
    kpts = exact + np.array([[0.0, 0.0], [0.0, -30.0]])  # second one 30 px off
    out = P.draw_matches_2d3d(img, kpts, pts3d, _T(), K, max_error_px=10.0)
    good = out[int(C), int(C) + 3].astype(int)  # on the circle of radius 3 around keypoint 0
    bad = out[int(C) - 10, int(C) + 23].astype(int)
    assert good[1] > good[0]  # green end
    assert bad[0] > bad[1]  # red end
    assert tuple(out[int(C) + 20, int(C) + 20]) == (255, 255, 255)  # projected 3D point


def test_ply_round_trip_through_trimesh(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    cols = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    P.write_ply(tmp_path / "c.ply", pts, cols)
    assert (tmp_path / "c.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    cloud = trimesh.load(tmp_path / "c.ply")
    np.testing.assert_array_equal(np.asarray(cloud.vertices, np.float32), pts)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], cols)
    P.write_ply(tmp_path / "f.ply", pts, np.full((50, 3), 1.0))  # float colours in [0, 1]
    assert np.all(np.asarray(trimesh.load(tmp_path / "f.ply").colors)[:, :3] == 255)
    with pytest.raises(ValueError, match="colors must be"):
        P.write_ply(tmp_path / "x.ply", pts, cols[:3])


def _frames():
    T = _T()
    rot = np.eye(4)
    rot[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # 90 degrees about x
    return [
        R.evaluate_frame("a", "a-2", "0", T, T.copy(), timings={"m": 0.1}),
        R.evaluate_frame("a", "a-2", "1", T, _T(dx=0.02)),  # 2 cm off
        R.evaluate_frame("b", "b-2", "0", T, None, failure="PnP failed"),
        R.evaluate_frame("b", "b-3", "0", T, T @ rot),  # turned about its own axis: t_err 0
    ]


def test_cm_degree_curve_is_mean_over_objects():
    curve = P.cm_degree_curve(_frames(), [1.0, 3.0, 100.0])
    # object a: errors 0 and 2 cm; object b: failed and 90 degrees
    np.testing.assert_allclose(curve, [(0.5 + 0.0) / 2, (1.0 + 0.0) / 2, (1.0 + 0.5) / 2])


def test_success_plot_is_a_png(tmp_path):
    ks = np.arange(1, 11)
    P.plot_success_curves(tmp_path / "p.png", {"ours": (ks, P.cm_degree_curve(_frames(), ks))}, "k (cm, deg)")
    img = cv2.imread(str(tmp_path / "p.png"))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100


def test_summary_sheets_one_per_sequence(tmp_path):
    frames = _frames()
    paths = P.write_summary_sheets(
        tmp_path,
        frames,
        load_image=lambda fr: np.zeros((200, 200), np.uint8),
        intrinsics=lambda fr: K,
        corners=lambda obj: CORNERS,
    )
    assert sorted(p.rsplit("/", 1)[1] for p in paths) == ["a__a-2.png", "b__b-2.png", "b__b-3.png"]
    sheet = cv2.cvtColor(cv2.imread(paths[0]), cv2.COLOR_BGR2RGB).astype(int)
    r, g, b = sheet[..., 0], sheet[..., 1], sheet[..., 2]
    assert np.any((g > 180) & (r < 80) & (b < 80))  # ground-truth box visible
    assert np.any((b > 180) & (r < 80) & (g < 80))  # estimated box visible
    with pytest.raises(ValueError, match="one label per panel"):
        P.write_sequence_sheet(tmp_path / "x.png", [], [], "empty")


def test_png_round_trip_keeps_rgb_order(tmp_path):
    img = np.zeros((4, 5, 3), np.uint8)
    img[1, 2] = (255, 10, 0)  # red in RGB
    P.write_png(tmp_path / "x.png", img)
    back = cv2.cvtColor(cv2.imread(str(tmp_path / "x.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, img)


def test_training_curves_average_the_loss_and_keep_validation_steps(tmp_path, capsys):
    """Running mean over the window (catches an off-by-one window or unsorted steps), validation metrics at
    their own steps (per-object keys left out), and `onepose train curve` writes the PNG from metrics.jsonl."""
    import json

    from onepose_jax.cli.main import main

    records = [{"step": s, "loss": float(s)} for s in (30, 10, 20, 40)]
    records += [{"step": 20, "val/val_precision": 0.5, "val/val_correct_per_frame/a": 3.0},
                {"step": 40, "val/val_precision": 0.7}]  # as train.logging writes them
    curves = P.training_curves(records, window=20)
    assert sorted(curves) == ["loss", "val_precision"]
    np.testing.assert_array_equal(curves["loss"][0], [10, 20, 30, 40])
    np.testing.assert_allclose(curves["loss"][1], [10, 15, 25, 35])  # steps (s - 20, s]
    np.testing.assert_array_equal(curves["val_precision"][0], [20, 40])
    np.testing.assert_allclose(curves["val_precision"][1], [0.5, 0.7])
    with pytest.raises(ValueError, match="window"):
        P.training_curves(records, window=0)
    # the last line is cut mid-write, as a killed or still running run leaves it: skipped
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records) + '{"step": 50, "lo')
    assert main(["train", "curve", "--workdir", str(tmp_path), "--out", str(tmp_path / "c.png"), "--window", "20"]) == 0
    img = cv2.imread(str(tmp_path / "c.png"))
    assert img is not None and img.shape[1] > img.shape[0] and img.std() > 0
    assert "val_precision 0.7" in capsys.readouterr().out
