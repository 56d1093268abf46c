"""LoFTR's 2D-2D matches lifted to the object model: more 2D-3D matches from what the model already knows.

Every model point is a track of observations in the reference images (`ObjectModel.obs_frame`, `obs_xy`). A
query crop matched by LoFTR against a reference view gives pairs (query pixel, reference pixel); a reference
pixel within `LiftConfig.radius_px` of an observation of that view is lifted to the observation's point, so the
pair becomes a 2D-3D match. The reference views matched are the `LiftConfig.views` nearest (in rotation) a first
pose: the 2D-3D matcher's own PnP pose of the frame, else the previous frame's pose, else evenly spaced views.

This departs from the reference's inference (which uses the 2D-3D matcher's matches only): `EstimateConfig.matches`
chooses "matcher" (the reference's), "loftr" (the lifted matches alone) or "both" (the two sets together).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class LiftConfig:
    """views: reference views matched per frame; radius_px: the largest distance (px, at the model's side) from a
    LoFTR reference pixel to the observation it is lifted to; thr: LoFTR's coarse threshold (None: the
    checkpoint's)."""

    views: int = 3
    """reference views matched per frame (those nearest the first pose)"""
    radius_px: float = 2.0
    """largest distance (px at the model's side) from a LoFTR reference pixel to the observation it lifts to"""
    thr: float | None = None
    """LoFTR's coarse threshold (None: the checkpoint's)"""

    def __post_init__(self) -> None:
        if self.views < 1 or not self.radius_px > 0:
            raise ValueError(f"need views >= 1 and radius_px > 0, got {self}")
        if self.thr is not None and not 0 <= self.thr <= 1:
            raise ValueError(f"thr must be in [0, 1], got {self.thr}")


class ReferenceViews:
    """The reference images of an object model at its side: grayscale crops [V, S, S] in [0, 1], their poses
    T_cam_obj [V, 4, 4], and per view a k-d tree of the observations' pixels (at the model's side) with their
    points. The capture is the model's (`sfm.object_model.reference_capture`: its provenance, or `capture`)."""

    def __init__(self, model, capture: str | Path | None = None):
        import cv2
        from onepose_jax.data.crop import resize_square
        from onepose_jax.data.onepose import CaptureError, read_sequence
        from onepose_jax.sfm.object_model import reference_capture
        from scipy.spatial import cKDTree

        if model.side is None:
            raise ValueError("lifting LoFTR matches needs an object model that records its side")
        root = reference_capture(model, capture, "lifting LoFTR matches")
        side = int(model.side)
        sequences: dict[str, object] = {}
        images, poses, trees, points = [], [], [], []
        obs_point = model.obs_point()
        for f, name in enumerate(model.frames):
            seq_name, _, file = name.split("/", 2)
            if seq_name not in sequences:
                sequences[seq_name] = read_sequence(root / seq_name)
            seq = sequences[seq_name]
            i = seq.names.index(Path(file).stem)
            crop = cv2.imread(str(seq.image_paths[i]), cv2.IMREAD_GRAYSCALE)
            if crop is None:
                raise CaptureError(f"{seq.image_paths[i]}: image cannot be decoded")
            image, A = resize_square(crop, side)
            images.append(image.astype(np.float32) / 255.0)
            poses.append(seq.T_cam_obj[i])
            rows = model.obs_frame == f
            xy = model.obs_xy[rows].astype(np.float64) @ A[:2, :2].T + A[:2, 2]  # color/ pixels -> the side's
            trees.append(cKDTree(xy) if len(xy) else None)
            points.append(obs_point[rows])
        self.images, self.T_cam_obj = np.stack(images), np.stack(poses)
        self._trees, self._points, self.side = trees, points, side

    def __len__(self) -> int:
        return len(self.images)

    def nearest(self, T_cam_obj: np.ndarray | None, k: int) -> np.ndarray:
        """The `k` views whose rotation is nearest that of `T_cam_obj`; evenly spaced views where it is None."""
        from onepose_jax.ops.geometry import rotation_error_deg

        k = min(k, len(self))
        if T_cam_obj is None:
            return np.unique(np.linspace(0, len(self) - 1, k).round().astype(int))
        ang = rotation_error_deg(self.T_cam_obj[:, :3, :3], np.asarray(T_cam_obj, np.float64)[None, :3, :3])
        return np.argsort(ang, kind="stable")[:k]

    def lift(self, view: int, xy: np.ndarray, radius_px: float) -> np.ndarray:
        """The model point [m] (-1: none) of each reference pixel [m, 2] of `view`: that of the nearest
        observation within `radius_px`."""
        tree = self._trees[view]
        if tree is None or len(xy) == 0:
            return np.full(len(xy), -1, np.int64)
        d, j = tree.query(np.asarray(xy, np.float64), distance_upper_bound=radius_px)
        out = np.full(len(xy), -1, np.int64)
        hit = np.isfinite(d)
        out[hit] = self._points[view][j[hit]]
        return out


class LoftrLifter:
    """`lifter(image, T_first)` -> (object points [m, 3], query pixels [m, 2]): LoFTR matches of a query crop at
    the model's side against the reference views nearest `T_first` (module docstring), lifted to model points."""

    def __init__(self, loftr, model, config: LiftConfig = LiftConfig(), capture: str | Path | None = None):
        from onepose_jax.pose.matchers import loftr_matcher

        self.config = config
        self.views = ReferenceViews(model, capture)
        self.points = np.asarray(model.points, np.float64)
        self._match = loftr_matcher(loftr, config.thr)

    def __call__(self, image: np.ndarray, T_first: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        image = np.asarray(image, np.float32)
        if image.shape != (self.views.side, self.views.side):
            raise ValueError(f"a query of {image.shape} for reference views of side {self.views.side}")
        pts, pix = [], []
        for v in self.views.nearest(T_first, self.config.views).tolist():
            k_query, k_ref, _ = self._match(image, self.views.images[v])
            point = self.views.lift(v, k_ref, self.config.radius_px)
            keep = point >= 0
            pts.append(self.points[point[keep]])
            pix.append(np.asarray(k_query, np.float64)[keep])
        if not pts:
            return np.zeros((0, 3)), np.zeros((0, 2))
        return np.concatenate(pts), np.concatenate(pix)
