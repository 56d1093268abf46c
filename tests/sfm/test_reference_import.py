"""The importer of the reference's SfM output: a folder in the reference's format (SPEC 2.5) becomes the same
points, features and tracks; bad folders are named."""

import json

import numpy as np
import pytest
from onepose_jax.cli.main import main
from onepose_jax.sfm.object_model import ObjectModel, ObjectModelError
from onepose_jax.sfm.reference_import import import_reference_model


def _reference_output(root, n=40, images=3, seed=0, elsewhere="/data/machine/of/the/authors"):
    """An object's output folder as the reference writes it; the 2D annotation paths are recorded as absolute
    paths of another machine (as in a downloaded output), the files themselves lie under `root`."""
    rng = np.random.default_rng(seed)
    obj = root / "sfm_output" / "outputs_softmax_loftr_loftr" / "0801-cup"
    anno = obj / "anno"
    anno.mkdir(parents=True)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    fine, coarse = rng.normal(size=(128, n)), rng.normal(size=(256, n))
    np.savez(anno / "anno_3d_average.npz", keypoints3d=xyz, descriptors3d=fine, scores3d=np.ones((n, 1)))
    np.savez(anno / "anno_3d_average_coarse.npz", keypoints3d=xyz, descriptors3d=coarse, scores3d=np.ones((n, 1)))
    entries, tracks = [], []
    for i in range(images):
        kp = rng.uniform(0, 512, (60, 2))
        seen = rng.choice(n, 25, replace=False)
        rows = rng.choice(60, 25, replace=False)
        f = root / "0801-cup" / "cup-1" / "anno_loftr" / f"{i}.json"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"keypoints2d": kp.tolist(), "scores2d": np.ones((60, 1)).tolist(),
                                 "assign_matrix": [rows.tolist(), seen.tolist()], "num_matches": 25}))
        entries.append({"anno_id": i, "anno_file": f"{elsewhere}/0801-cup/cup-1/anno_loftr/{i}.json",
                        "img_file": f"{elsewhere}/0801-cup/cup-1/color/{i}.png", "pose_file": ""})
        tracks += [(int(p), i, kp[r]) for p, r in zip(seen, rows, strict=True)]
    (anno / "anno_2d.json").write_text(json.dumps(entries))
    return obj, xyz, fine, coarse, tracks


def test_imports_points_features_and_tracks(tmp_path):
    obj, xyz, fine, coarse, tracks = _reference_output(tmp_path)
    model = import_reference_model(obj, data_root=tmp_path)
    np.testing.assert_array_equal(model.points, xyz)
    np.testing.assert_array_equal(model.desc_fine, fine.T.astype(np.float32))
    np.testing.assert_array_equal(model.desc_coarse, coarse.T.astype(np.float32))
    assert len(model.obs_frame) == len(tracks) and model.provenance["2d_annotations_not_found"] == 0
    got = sorted((int(p), int(f), tuple(np.round(xy, 4))) for p, f, xy in zip(model.obs_point(), model.obs_frame,
                                                                               model.obs_xy, strict=True))
    want = sorted((p, f, tuple(np.round(xy.astype(np.float32), 4))) for p, f, xy in tracks)
    assert got == want


def test_cli_writes_a_loadable_model_and_names_bad_folders(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("ONEPOSE_DEBUG", raising=False)
    obj, xyz, *_ = _reference_output(tmp_path)
    out = tmp_path / "ours"
    # without --data-root the default (two levels above anno/) does not hold the 2D annotations: points only
    assert main(["import-model", str(obj / "anno"), "--out", str(out)]) == 0
    assert "3 2D annotation files not found" in capsys.readouterr().out
    assert ObjectModel.load(out).num_points == len(xyz)
    assert main(["import-model", str(obj), "--out", str(out), "--overwrite", "--data-root", str(tmp_path)]) == 0
    assert len(ObjectModel.load(out).obs_frame) == 75
    assert main(["import-model", str(tmp_path), "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a reference SfM output folder" in err[0]
    (obj / "anno" / "anno_3d_average_coarse.npz").unlink()
    with pytest.raises(ObjectModelError, match="anno_3d_average_coarse.npz: missing"):
        import_reference_model(obj)
