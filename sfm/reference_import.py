"""Import the torch reference's SfM output as an object model, so users who hold reference outputs run our
estimator on them (SPEC 2.5: `anno/anno_3d_average.npz`, `anno/anno_3d_average_coarse.npz`, `anno/anno_2d.json`).

    anno_3d_average.npz         keypoints3d [N, 3], descriptors3d [Cf, N] (fine, averaged), scores3d [N, 1]
    anno_3d_average_coarse.npz  the same points with descriptors3d [Cc, N] (coarse)
    anno_2d.json                [{anno_id, anno_file, img_file, pose_file}] per reference image; each anno_file
                                holds keypoints2d [K, 2] and assign_matrix [2, k] (2D index, 3D index)

The tracks come from the 2D annotations when their files can be found (as recorded, or by file name next to
the recorded place under the given folder); without them the model has points and features but no
observations, which is all the estimator needs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from onepose_jax.sfm.object_model import ObjectModel, ObjectModelError, read_arrays


def _anno_dir(path: Path) -> Path:
    for candidate in (path, path / "anno"):
        if (candidate / "anno_3d_average.npz").is_file():
            return candidate
    raise ObjectModelError(f"{path}: no anno_3d_average.npz here or in anno/ (not a reference SfM output folder)")


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    arrays = read_arrays(path, missing=f"{path}: missing (the reference writes it beside anno_3d_average.npz)")
    for key in ("keypoints3d", "descriptors3d"):
        if key not in arrays:
            raise ObjectModelError(f"{path}: no {key!r} array (a reference anno_3d file has keypoints3d, "
                                   "descriptors3d, scores3d)")
    return arrays


def _find(recorded: str, root: Path) -> Path | None:
    p = Path(recorded)
    if p.is_file():
        return p
    # recorded on another machine: the same file under `root`, matched on as many trailing parts as exist
    for k in range(min(len(p.parts), 4), 0, -1):
        candidate = root.joinpath(*p.parts[-k:])
        if candidate.is_file():
            return candidate
    return None


def import_reference_model(path: str | Path, data_root: str | Path | None = None) -> ObjectModel:
    """The reference's SfM output of one object (its folder or its `anno/` folder) as an `ObjectModel`.

    data_root: where the recorded 2D annotation files are looked up when their recorded paths do not exist
    (default: the parent of the output folder).
    """
    anno = _anno_dir(Path(path))
    fine = _read_npz(anno / "anno_3d_average.npz")
    coarse = _read_npz(anno / "anno_3d_average_coarse.npz")
    points = np.asarray(fine["keypoints3d"], np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ObjectModelError(f"{anno / 'anno_3d_average.npz'}: keypoints3d must be [N, 3], got {points.shape}")
    n = len(points)
    for name, arrays in (("anno_3d_average.npz", fine), ("anno_3d_average_coarse.npz", coarse)):
        d = np.asarray(arrays["descriptors3d"])
        if d.ndim != 2 or d.shape[1] != n:
            raise ObjectModelError(f"{anno / name}: descriptors3d must be [C, {n}] (stored transposed), got {d.shape}")
        if name.endswith("coarse.npz") and not np.allclose(arrays["keypoints3d"], points):
            raise ObjectModelError(f"{anno / name}: keypoints3d differ from anno_3d_average.npz's")
    frames, obs_point, obs_frame, obs_xy, missing = [], [], [], [], 0
    listing = anno / "anno_2d.json"
    root = Path(data_root) if data_root is not None else anno.parent.parent
    if listing.is_file():
        try:
            entries = json.loads(listing.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ObjectModelError(f"{listing}: not valid JSON ({err})") from None
        for entry in entries:
            found = _find(str(entry.get("anno_file", "")), root)
            if found is None:
                missing += 1
                continue
            try:
                ann = json.loads(found.read_text())
                kp2d = np.asarray(ann["keypoints2d"], np.float64).reshape(-1, 2)
                assign = np.asarray(ann["assign_matrix"], np.int64).reshape(2, -1)
            except (OSError, json.JSONDecodeError, KeyError, ValueError) as err:
                raise ObjectModelError(f"{found}: not a reference 2D annotation ({err})") from None
            if assign.size and (assign[1].max() >= n or assign[0].max() >= len(kp2d)):
                raise ObjectModelError(f"{found}: assign_matrix indexes beyond {len(kp2d)} keypoints / {n} points")
            f = len(frames)
            frames.append(str(entry.get("img_file", found.name)))
            obs_point.append(assign[1])
            obs_frame.append(np.full(assign.shape[1], f, np.int64))
            obs_xy.append(kp2d[assign[0]])
    def cat(xs, shape, dtype):
        return np.concatenate(xs).astype(dtype) if xs else np.zeros(shape, dtype)

    provenance = {"builder": "reference-import", "source": str(anno), "images_with_2d_annotations": len(frames),
                  "2d_annotations_not_found": missing}
    return ObjectModel.from_observations(
        points, np.asarray(coarse["descriptors3d"], np.float32).T, np.asarray(fine["descriptors3d"], np.float32).T,
        cat(obs_point, (0,), np.int64), cat(obs_frame, (0,), np.int64), cat(obs_xy, (0, 2), np.float64),
        frames=frames, provenance=provenance)
