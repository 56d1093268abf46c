"""Object pose estimation (SPEC 4): each query frame matched to an object model, the reference's PnP-RANSAC,
and an optional refinement of the pose on the inliers.

The query of a frame (the reference's evaluation protocol, `--crop gt-box`): the sequence's `color/` crop (cut
by the projected 3D box under the true pose, as the reference's parser makes it) with its `intrin_ba/` K,
resized to the matcher's side (`EstimateConfig.size`; the resize's pixel-centre map goes into K). Any
`Matcher2D3D` (`eval.match_2d3d`: the OnePose++ matcher against an object model, or the SIFT baseline) gives
the 2D-3D matches; `ops.pnp.ransac_pnp` the pose (a failure is recorded with its reason, never an identity
pose); `ops.pnp.refine_pose` refines it on the inliers (points padded to size buckets, so every frame reuses
one compiled solve per bucket). The pose `T_cam_obj` does not depend on the crop: it is the camera's pose.

Records (`estimate_sequence`) are JSON-ready dicts: frame, status ("ok" or the PnP failure), matches,
inliers, T_cam_obj (4x4 list or None) and seconds per stage (match, pnp, refine). `write_estimates` writes
them as `<out>/<sequence>/estimates.json` and each solved pose as `<out>/<sequence>/poses/<frame>.txt` (the
4x4 text format of `poses_ba/`); `frame_results` turns them into `eval.report.FrameResult`s against the
sequence's true poses (ADD(-S) and Proj2D where the object folder holds `model.ply`, `diameter.txt` and the
sequence `intrin/`).
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from onepose_jax.ops.pnp import PnPConfig, RefineConfig, ransac_pnp


@dataclass(frozen=True)
class EstimateConfig:
    """size: side of the query crops the matcher sees (multiple of 8); pnp: the PnP-RANSAC settings (the
    reference's threshold is 3.3 px on OnePose data, 8 px on OnePose_LowTexture, `ops.pnp.PNP_THRESHOLDS`);
    refine: refine each solved pose on its inliers (`refine_config`)."""

    size: int = 256
    pnp: PnPConfig = field(default_factory=PnPConfig)
    refine: bool = True
    refine_config: RefineConfig = field(default_factory=RefineConfig)

    def __post_init__(self) -> None:
        if self.size < 64 or self.size % 8:
            raise ValueError(f"size must be a multiple of 8 and >= 64, got {self.size}")


def query_views(seq_dir: str | Path, size: int) -> Iterator[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(frame name, image [size, size] float32 in [0, 1], K of that image, true T_cam_obj) of each frame of a
    OnePose-layout sequence: its `color/` crop resized (K from `intrin_ba/`)."""
    import cv2
    from onepose_jax.data.onepose import CaptureError, read_sequence

    seq = read_sequence(seq_dir)
    for i, name in enumerate(seq.names):
        crop = cv2.imread(str(seq.image_paths[i]), cv2.IMREAD_GRAYSCALE)
        if crop is None:
            raise CaptureError(f"{seq.image_paths[i]}: image cannot be decoded")
        if crop.shape[0] != crop.shape[1]:
            raise CaptureError(f"{seq.image_paths[i]}: color/ crops must be square, got {crop.shape}")
        r = size / crop.shape[0]
        image = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR)
        K = np.array([[r, 0, (r - 1) / 2], [0, r, (r - 1) / 2], [0, 0, 1.0]]) @ seq.K_crop[i]
        yield name, image.astype(np.float32) / 255.0, K, seq.T_cam_obj[i]


@functools.cache
def _refine_program(config: RefineConfig):
    import jax
    from onepose_jax.ops.pnp import refine_pose

    return jax.jit(lambda T0, X, x, K, w: refine_pose(T0, X, x, K, w, config))


def refine_padded(T0: np.ndarray, points3d: np.ndarray, points2d: np.ndarray, K: np.ndarray,
                  config: RefineConfig | None = None) -> tuple[np.ndarray, int]:
    """`ops.pnp.refine_pose` of k matches, padded to a size bucket (`nets.points.point_bucket`, at least 32)
    with zero weights; returns (pose [4, 4] float64, optimistix result code)."""
    import jax.numpy as jnp
    from onepose_jax.nets.points import point_bucket

    config = RefineConfig() if config is None else config
    k = len(points3d)
    n = point_bucket(k, minimum=32)
    X = np.zeros((n, 3), np.float32)
    x = np.zeros((n, 2), np.float32)
    w = np.zeros(n, bool)
    X[:k], x[:k], w[:k] = points3d, points2d, True
    X[k:] = points3d[:1]  # padding rows repeat a real point (finite projections), weight 0
    x[k:] = points2d[:1]
    T, code = _refine_program(config)(jnp.asarray(T0, jnp.float32), jnp.asarray(X), jnp.asarray(x),
                                      jnp.asarray(K, jnp.float32), jnp.asarray(w))
    return np.asarray(T, np.float64), int(code)


def estimate_sequence(match, seq_dir: str | Path, config: EstimateConfig = EstimateConfig()) -> list[dict[str, Any]]:
    """Per-frame records of a query sequence (see the module docstring); `match` is a `Matcher2D3D`."""
    records = []
    for name, image, K, _ in query_views(seq_dir, config.size):
        t0 = time.perf_counter()
        pts3d, pts2d = match(image)
        t1 = time.perf_counter()
        pnp = ransac_pnp(pts3d, pts2d, K, config.pnp)
        t2 = time.perf_counter()
        T, status = pnp.T_cam_obj, pnp.status
        seconds = {"match": t1 - t0, "pnp": t2 - t1}
        if pnp.ok and config.refine and pnp.inliers.sum() >= 3:
            T, _ = refine_padded(pnp.T_cam_obj, pts3d[pnp.inliers], pts2d[pnp.inliers], K, config.refine_config)
            seconds["refine"] = time.perf_counter() - t2
        records.append({"frame": name, "status": status, "matches": int(len(pts3d)),
                        "inliers": int(pnp.inliers.sum()), "T_cam_obj": None if T is None else T.tolist(),
                        "seconds": seconds})
    return records


def write_estimates(out: str | Path, sequence: str, records: list[dict[str, Any]]) -> Path:
    """`<out>/<sequence>/estimates.json` and `poses/<frame>.txt` for each solved frame; returns the folder."""
    from onepose_jax.ops.files import atomic_write_text

    folder = Path(out) / sequence
    (folder / "poses").mkdir(parents=True, exist_ok=True)
    for r in records:
        if r["T_cam_obj"] is not None:
            text = "\n".join(" ".join(f"{v:.10g}" for v in row) for row in r["T_cam_obj"]) + "\n"
            atomic_write_text(folder / "poses" / f"{r['frame']}.txt", text)
    atomic_write_text(folder / "estimates.json", json.dumps(records, indent=1) + "\n")
    return folder


def frame_results(records: list[dict[str, Any]], seq_dir: str | Path, object_name: str | None = None) -> list:
    """`eval.report.FrameResult`s of a sequence's records against its true poses (`poses_ba/`), with ADD(-S)
    (`model.ply` and `diameter.txt` of the object folder) and Proj2D (the sequence's `intrin/`) where present."""
    from onepose_jax.data.onepose import read_sequence
    from onepose_jax.eval.report import evaluate_frame

    seq_dir = Path(seq_dir)
    seq = read_sequence(seq_dir)
    obj_dir = seq_dir.parent
    points = None
    if (obj_dir / "model.ply").is_file():  # ADD over the mesh's vertices, as the reference's model_eval.ply
        import trimesh

        points = np.asarray(trimesh.load(str(obj_dir / "model.ply"), force="mesh", process=False).vertices, np.float64)
    diameter = float((obj_dir / "diameter.txt").read_text().split()[0]) if (obj_dir / "diameter.txt").is_file() \
        else None
    index = {n: i for i, n in enumerate(seq.names)}
    out = []
    for r in records:
        i = index[r["frame"]]
        T = None if r["T_cam_obj"] is None else np.asarray(r["T_cam_obj"])
        out.append(evaluate_frame(object_name or obj_dir.name, seq_dir.name, r["frame"], seq.T_cam_obj[i], T,
                                  failure=None if r["status"] == "ok" else r["status"],
                                  model_points=points if diameter is not None else None, diameter_m=diameter,
                                  K_full=None if seq.K_full is None else seq.K_full[i], timings=r["seconds"]))
    return out
