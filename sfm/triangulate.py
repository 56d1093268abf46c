"""Triangulation with the known poses held fixed (SPEC 2.3), through pycolmap: the only module that imports it.

The reference's recipe: one PINHOLE camera per image from `intrin_ba/` (prior focal length set), the poses of
`poses_ba/` as `cam_from_world` (the COLMAP world is the object frame), keypoints + 0.5 (COLMAP's pixel-centre
convention), each unordered pair's matches imported once, COLMAP's two-view verification with its default
options (`verify_matches` on the pair list: what `colmap matches_importer --match_type pairs` runs), then
`triangulate_points` with intrinsics fixed (what `colmap point_triangulator` runs; poses stay fixed).
`verification="known-poses"` replaces RANSAC by the epipolar (Sampson) test under the known relative pose
(`guided_geometric_verification`), which keeps fewer outliers (../shared/notes/pycolmap-known-poses.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

#: the seed of COLMAP's RANSAC in two-view verification and of the triangulator (fixed: a capture gives the same
#: model on every run)
RANDOM_SEED = 0


@dataclass(frozen=True)
class Triangulated:
    """points [P, 3] (object frame), error [P] (COLMAP's mean reprojection error, px), and the tracks as
    observation rows: obs_point [M], obs_image [M], obs_kp [M] (index into that image's keypoints)."""

    points: np.ndarray
    error: np.ndarray
    obs_point: np.ndarray
    obs_image: np.ndarray
    obs_kp: np.ndarray


def _reconstruction(names, K, T_cam_obj, size_wh):
    import pycolmap

    rec = pycolmap.Reconstruction()
    for i, name in enumerate(names):
        fx, fy, cx, cy = K[i][0, 0], K[i][1, 1], K[i][0, 2], K[i][1, 2]
        cam = pycolmap.Camera(model="PINHOLE", width=int(size_wh[0]), height=int(size_wh[1]),
                              params=[fx, fy, cx, cy], camera_id=i + 1)
        cam.has_prior_focal_length = True
        rec.add_camera_with_trivial_rig(cam)
        img = pycolmap.Image(name=name, camera_id=i + 1, image_id=i + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(T_cam_obj[i][:3, :3], np.float64)),
                                np.asarray(T_cam_obj[i][:3, 3], np.float64))
        rec.add_image_with_trivial_frame(img, pose)
    return rec


def triangulate(
    workdir: str | Path,
    names: list[str],
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    size_wh: tuple[int, int],
    keypoints: list[np.ndarray],
    pairs: np.ndarray,
    index_matches: list[np.ndarray],
    *,
    verification: Literal["colmap", "known-poses"] = "colmap",
) -> Triangulated:
    """Write the database and the empty model under `workdir`, verify, triangulate; returns the tracks.

    keypoints[i] [K_i, 2]: pixel positions (the grid points; +0.5 is added here); pairs [P, 2] with
    index_matches[p] [M_p, 2]. The triangulated model is written to `workdir/model`.
    """
    import pycolmap

    pycolmap.logging.minloglevel = 2
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    db_path = work / "database.db"
    if db_path.exists():
        db_path.unlink()
    rec = _reconstruction(names, K, T_cam_obj, size_wh)
    seen: dict[tuple[int, int], np.ndarray] = {}
    for (i, j), m in zip(np.asarray(pairs).tolist(), index_matches, strict=True):
        if i == j or len(m) == 0:
            continue
        key = (min(i, j), max(i, j))
        if key not in seen:  # the reference imports each unordered pair once (the first listed)
            seen[key] = np.asarray(m, np.int64) if i < j else np.asarray(m, np.int64)[:, ::-1]
    with pycolmap.Database.open(str(db_path)) as db, pycolmap.DatabaseTransaction(db):
        for cam in rec.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for image_id, im in rec.images.items():
            db.write_image(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=image_id), use_image_id=True)
        for i, kp in enumerate(keypoints):
            db.write_keypoints(i + 1, (np.asarray(kp, np.float64).reshape(-1, 2) + 0.5).astype(np.float32))
        for (i, j), m in seen.items():
            db.write_matches(i + 1, j + 1, np.ascontiguousarray(m, np.uint32))
    pair_file = work / "pairs.txt"
    pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in seen))
    two_view = pycolmap.TwoViewGeometryOptions()
    two_view.ransac.random_seed = RANDOM_SEED  # COLMAP seeds from the clock by default: runs would differ
    if verification == "colmap":
        pycolmap.verify_matches(str(db_path), str(pair_file), options=two_view)
    elif verification == "known-poses":
        pycolmap.guided_geometric_verification(rec, str(db_path), two_view_geometry_options=two_view)
    else:
        raise ValueError(f"verification must be 'colmap' or 'known-poses', got {verification!r}")
    images = work / "images"
    images.mkdir(exist_ok=True)
    out = work / "model"
    out.mkdir(exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = RANDOM_SEED
    opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
    result = pycolmap.triangulate_points(rec, str(db_path), str(images), str(out), clear_points=True,
                                         options=opts, refine_intrinsics=False)
    pycolmap.logging.minloglevel = 2
    ids = sorted(result.points3D)
    points = np.array([result.points3D[p].xyz for p in ids], np.float64).reshape(-1, 3)
    error = np.array([result.points3D[p].error for p in ids], np.float64)
    rows = [(n, el.image_id - 1, el.point2D_idx) for n, p in enumerate(ids)
            for el in result.points3D[p].track.elements]
    arr = np.asarray(rows, np.int64).reshape(-1, 3)
    return Triangulated(points, error, arr[:, 0], arr[:, 1], arr[:, 2])
