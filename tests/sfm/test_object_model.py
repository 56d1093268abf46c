"""sfm/object_model.py: the object model type, its file format and its validation."""

import json

import numpy as np
import pytest
from onepose_jax.sfm.object_model import ARRAYS, MANIFEST, ObjectModel, ObjectModelError


def _model(n=5, seed=0):
    rng = np.random.default_rng(seed)
    obs_point = np.array([3, 0, 1, 0, 2, 4, 4, 1])
    return ObjectModel.from_observations(
        rng.normal(size=(n, 3)), rng.normal(size=(n, 8)), rng.normal(size=(n, 4)), obs_point,
        obs_frame=np.array([0, 1, 1, 0, 2, 0, 2, 2]), obs_xy=rng.uniform(0, 64, (8, 2)),
        frames=("seq-1/color/0.png", "seq-1/color/2.png", "seq-1/color/4.png"),
        provenance={"builder": "unit-test", "weights_sha256": "ab" * 32})


def test_from_observations_groups_tracks_by_point():
    m = _model()
    np.testing.assert_array_equal(m.track_start, [0, 2, 4, 5, 6, 8])
    np.testing.assert_array_equal(m.track_lengths, [2, 2, 1, 1, 2])
    np.testing.assert_array_equal(m.obs_point(), [0, 0, 1, 1, 2, 3, 4, 4])
    np.testing.assert_array_equal(m.obs_frame, [1, 0, 1, 2, 2, 0, 0, 2])  # stable within a point
    np.testing.assert_array_equal(m.observed_in(0), [0, 3, 4])
    np.testing.assert_array_equal(m.observed_in("seq-1/color/4.png"), [1, 2, 4])
    assert m.points.dtype == np.float32 and m.track_start.dtype == np.int64 and m.obs_frame.dtype == np.int32


def test_save_load_round_trip(tmp_path):
    m = _model()
    out = m.save(tmp_path / "model")
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, ARRAYS]
    back = ObjectModel.load(out)
    for k in ("points", "desc_coarse", "desc_fine", "track_start", "obs_frame", "obs_xy"):
        np.testing.assert_array_equal(getattr(back, k), getattr(m, k))
    assert back.frames == m.frames and back.provenance == m.provenance
    with pytest.raises(ObjectModelError, match="already exists"):
        m.save(out)
    m.save(out, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # nothing left behind


@pytest.mark.usefixtures("unchecked")  # our ObjectModelError messages, not the shape checker's
def test_inconsistent_models_are_refused():
    m = _model()
    base = dict(points=m.points, desc_coarse=m.desc_coarse, desc_fine=m.desc_fine, track_start=m.track_start,
                obs_frame=m.obs_frame, obs_xy=m.obs_xy, frames=m.frames)
    cases = {
        "points must be": dict(points=m.points[:, :2]),
        "has no points": dict(points=np.zeros((0, 3)), desc_coarse=np.zeros((0, 8)), desc_fine=np.zeros((0, 4)),
                              track_start=[0], obs_frame=[], obs_xy=np.zeros((0, 2))),
        "desc_fine must be": dict(desc_fine=m.desc_fine[:3]),
        "points has non-finite": dict(points=np.where(np.eye(5, 3) > 0, np.nan, m.points)),
        "track_start must be": dict(track_start=m.track_start[::-1]),
        "counts 8 observations": dict(obs_frame=m.obs_frame[:7]),
        "must index the 3 reference frames": dict(obs_frame=np.where(m.obs_frame == 2, 3, m.obs_frame)),
        "must hold integers": dict(obs_frame=m.obs_frame + 0.5),
    }
    for message, change in cases.items():
        with pytest.raises(ObjectModelError, match=message):
            ObjectModel(**{**base, **change})


def test_load_names_the_file_and_the_problem(tmp_path):
    with pytest.raises(ObjectModelError, match="no such object model folder"):
        ObjectModel.load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ObjectModelError, match="no object_model.json"):
        ObjectModel.load(tmp_path / "empty")
    out = _model().save(tmp_path / "m")
    manifest = json.loads((out / MANIFEST).read_text())
    (out / MANIFEST).write_text(json.dumps({**manifest, "version": 99}))
    with pytest.raises(ObjectModelError, match="version 99; this code reads version 1"):
        ObjectModel.load(out)
    (out / MANIFEST).write_text(json.dumps({**manifest, "num_points": 6}))
    with pytest.raises(ObjectModelError, match="num_points is 6 but the arrays have 5"):
        ObjectModel.load(out)
    (out / MANIFEST).write_text("{truncated")
    with pytest.raises(ObjectModelError, match="object_model.json: not valid JSON"):
        ObjectModel.load(out)
    (out / MANIFEST).write_text(json.dumps(manifest))
    data = (out / ARRAYS).read_bytes()
    (out / ARRAYS).write_bytes(data[: len(data) // 2])
    with pytest.raises(ObjectModelError, match="object_model.npz: cannot read the arrays"):
        ObjectModel.load(out)
    with pytest.raises(ObjectModelError, match="not JSON-ready"):
        ObjectModel(**{k: getattr(_model(), k) for k in ("points", "desc_coarse", "desc_fine", "track_start",
                                                        "obs_frame", "obs_xy", "frames")},
                    provenance={"bad": {1, 2}}).save(tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
