"""Finding the object without ground truth (pose.detect, `--crop detect`): the detector places a known crop in a
frame where it was pasted by a known affine map; the tracked box is the true box under the true pose; the
detect-and-track loop reads full frames only and gives back the true poses with exact matches."""


import numpy as np
import pytest
from onepose_jax.pose.detect import DetectConfig, Detector, track_box
from onepose_jax.pose.estimate import EstimateConfig, estimate_sequence_detect


def _test_sequence(capture):
    from onepose_jax.data.onepose import read_sequence

    return read_sequence(sorted(p for p in capture.iterdir() if p.is_dir())[-1])


def test_the_tracked_box_under_the_true_pose_is_the_true_box(capture):
    from onepose_jax.data.crop import box_from_corners
    from onepose_jax.pose.detect import read_corners

    seq = _test_sequence(capture)
    corners = read_corners(capture)
    for i in range(len(seq.names)):
        np.testing.assert_array_equal(track_box(corners, seq.T_cam_obj[i], seq.K_full[i]),
                                      box_from_corners(seq.reproj_box[i]))
    behind = seq.T_cam_obj[0].copy()
    behind[2, 3] = -behind[2, 3]  # the object behind the camera
    assert track_box(corners, behind, seq.K_full[0]) is None


@pytest.mark.slow
def test_the_detector_finds_a_pasted_reference_view():
    """A photograph crop pasted into a grey frame by a known rotation and shift: the detected box is the
    crop's box mapped by that affine map (to the pixel), and a blank frame gives no detection."""
    import cv2
    from onepose_jax.nets.pretrained import load_loftr
    from skimage import data

    ref = cv2.resize(data.astronaut()[..., 1], (256, 256), interpolation=cv2.INTER_AREA)
    box = np.array([[60.0, 50], [200, 50], [200, 210], [60, 210]])  # an object box inside the crop
    A = cv2.getRotationMatrix2D((128, 128), 12.0, 1.0)
    A[:, 2] += (250, 150)
    frame = cv2.warpAffine(ref, A, (640, 480), borderValue=128)
    loftr, _ = load_loftr()
    det = Detector(loftr, [(np.full((256, 256), 128, np.uint8), box), (ref, box)],
                   DetectConfig(query_side=320, reference_side=128))
    found = det.detect(frame)
    assert found is not None and found.view == 1 and found.inliers >= 20
    expected = box @ A[:, :2].T + A[:, 2]
    lo, hi = expected.min(0), expected.max(0)
    np.testing.assert_allclose(found.box, [lo[0], lo[1], hi[0], hi[1]], atol=3.0)
    assert det.detect(np.full((480, 640), 128, np.uint8)) is None


class _Oracle:
    """The true box for a detection; a matcher with exact matches in whatever crop the loop cuts, which it
    re-derives from the true poses (a tracked frame's box is the box of the previous true pose)."""

    def __init__(self, seq, corners, size, redetect):
        import trimesh
        from onepose_jax.data.crop import box_from_corners
        from onepose_jax.eval.metrics import sample_surface

        self.seq, self.corners, self.size = seq, corners, size
        self.X = sample_surface(trimesh.load(seq.path.parent / "model.ply", force="mesh"), 200, seed=0)
        self.config = DetectConfig(redetect_inliers=redetect)
        self.box = [box_from_corners(b) for b in seq.reproj_box]
        self.frame, self.detected = 0, []

    def detect(self, frame):
        from onepose_jax.pose.detect import Detection

        self.detected.append(self.frame)
        return Detection(self.box[self.frame], 0, 99, 99)

    def __call__(self, image):
        from onepose_jax.data.crop import plan_box_crop
        from onepose_jax.ops.geometry import project_points

        i = self.frame
        self.frame += 1
        box = self.box[i] if i in self.detected else track_box(self.corners, self.seq.T_cam_obj[i - 1],
                                                               self.seq.K_full[i])
        K = plan_box_crop(box, self.size).intrinsics(self.seq.K_full[i])
        return self.X, project_points(K, self.seq.T_cam_obj[i], self.X)


@pytest.mark.parametrize("redetect", [0, 10**6])
def test_detect_then_track_gives_the_true_poses(capture, redetect):
    from onepose_jax.pose.detect import read_corners

    seq = _test_sequence(capture)
    oracle = _Oracle(seq, read_corners(capture), 128, redetect)
    records = estimate_sequence_detect(oracle, seq.path, oracle, oracle.corners,
                                       EstimateConfig(side=128, crop="detect"), warmup=False)
    assert [r.status for r in records] == ["ok"] * 3
    expect = ["detect", "track", "track"] if redetect == 0 else ["detect"] * 3
    assert [r.crop for r in records] == expect
    for r, T in zip(records, seq.T_cam_obj, strict=True):
        np.testing.assert_allclose(r.T_cam_obj, T, atol=1e-4)


def test_frames_where_nothing_is_found_are_recorded_and_redetected(capture):
    seq = _test_sequence(capture)

    class Nothing:
        config = DetectConfig()
        calls = 0

        def detect(self, frame):
            self.calls += 1
            return None

    nothing = Nothing()
    records = estimate_sequence_detect(lambda image: (np.zeros((0, 3)), np.zeros((0, 2))), seq.path, nothing,
                                       np.zeros((8, 3)), EstimateConfig(side=128, crop="detect"), warmup=False)
    assert [r.status for r in records] == ["not-detected"] * 3 and nothing.calls == 3
    assert all(r.T_cam_obj is None and r.box is None for r in records)


def test_full_frames_need_no_pose_and_missing_ones_are_named(capture, tmp_path):
    import shutil

    from onepose_jax.data.onepose import CaptureError, read_full_frames

    seq = _test_sequence(capture)
    bare = tmp_path / "bare"
    shutil.copytree(seq.path / "color_full", bare / "color_full")
    shutil.copytree(seq.path / "intrin", bare / "intrin")
    names, paths, K = read_full_frames(bare)  # no color/, intrin_ba/ or poses_ba/
    assert names == seq.names and K.shape == (3, 3, 3)
    np.testing.assert_array_equal(K, seq.K_full)
    shutil.rmtree(bare / "intrin")
    with pytest.raises(CaptureError, match="no full-frame intrinsics"):
        read_full_frames(bare)
    with pytest.raises(CaptureError, match="no full frames"):
        read_full_frames(tmp_path)
