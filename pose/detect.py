"""Finding the object without ground truth: the query crop of `onepose estimate --crop detect` (SPEC 4, demo).

A user's query video has no true pose to cut the object's crop by. As the reference's demo does, the first frame
is *detected*: the full frame is matched with LoFTR against evenly spaced reference views of the object model
(the `color/` crops of its reference sequence), an affine map from each reference crop to the frame is fitted by
RANSAC (`cv2.estimateAffine2D`, 6 px), and the view with the most inliers places the object: the object's 3D box
as that reference view sees it (its corners projected with the view's known pose) mapped into the frame gives
the box. (The reference maps the whole reference crop's corners instead; a crop is a square of the box's
width, so that box is too tall for a wide object.) Later frames are *tracked*: the object's 3D box projected under the previous
frame's estimated pose gives the box, as the true pose gives it in the `gt-box` protocol. A frame re-detects when
the previous frame has no pose or fewer PnP inliers than `redetect_inliers` (the reference's 20).

`Detector(loftr, reference_images, config).detect(frame)` -> a `Detection` (box and the winning view) or None;
`track_box` is the tracked box. Both boxes are crops of the reference's rule (`data.crop.plan_box_crop`: a
square of the box's width around its centre).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float
from onepose_jax.ops.side import check_side


@dataclass(frozen=True)
class DetectConfig:
    """references: reference views matched per detection (the reference matches 15; 8 halves the CPU time of a
    detection); ransac_px: the affine RANSAC threshold in frame pixels (the reference's 6); min_inliers: fewest
    affine inliers that place the object; redetect_inliers: re-detect after a frame with fewer PnP inliers (the
    reference's 20); query_side: the long side the full frame is matched at, reference_side: the side the
    reference crops are matched at (multiples of 8; their ratio keeps an object that fills a reference crop at
    about the scale it has in a full frame)."""

    references: int = 8
    ransac_px: float = 6.0
    min_inliers: int = 8
    redetect_inliers: int = 20
    query_side: int = 320
    reference_side: int = 128

    def __post_init__(self) -> None:
        if self.references < 1 or self.min_inliers < 3 or self.redetect_inliers < 0:
            raise ValueError(f"need references >= 1, min_inliers >= 3, redetect_inliers >= 0, got {self}")
        check_side(self.query_side, "query_side")
        check_side(self.reference_side, "reference_side")
        if not self.ransac_px > 0:
            raise ValueError(f"ransac_px must be > 0, got {self.ransac_px}")


@dataclass(frozen=True)
class Detection:
    """box [4] int (x0, y0, x1, y1) in full-frame pixels; view: index of the winning reference view; inliers:
    its affine RANSAC inliers; matches: its LoFTR matches."""

    box: np.ndarray
    view: int
    inliers: int
    matches: int


def _resize_to(image: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    interp = cv2.INTER_AREA if w < image.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interp)


def _box_of(points: np.ndarray) -> np.ndarray:
    """Integer box (floor of the minimum, ceil of the maximum) of points [n, 2]."""
    lo, hi = np.floor(points.min(0)), np.ceil(points.max(0))
    return np.array([lo[0], lo[1], hi[0], hi[1]], np.int64)


class Detector:
    """The first-frame detector: LoFTR (`nets.loftr.LoFTR`, eval mode) matches of a full frame against
    reference crops (uint8 or float grayscale, square), the best affine fit's box (module docstring)."""

    def __init__(self, loftr, reference_views: list[tuple[np.ndarray, np.ndarray]],
                 config: DetectConfig = DetectConfig()):
        from onepose_jax.pose.matchers import loftr_matcher

        if not reference_views:
            raise ValueError("the detector needs at least one reference view")
        self.config = config
        self._match = loftr_matcher(loftr)
        self._refs, self._corners = [], []
        side = config.reference_side
        for im, corners in reference_views:
            im, corners = np.asarray(im), np.asarray(corners, np.float64)
            if im.ndim != 2 or im.shape[0] != im.shape[1]:
                raise ValueError(f"reference views must be square grayscale crops, got {im.shape}")
            if corners.ndim != 2 or corners.shape[1] != 2 or not np.all(np.isfinite(corners)):
                raise ValueError(f"reference box corners must be finite [n, 2] pixels, got {corners.shape}")
            scaled = _resize_to(im, side, side)
            self._refs.append(scaled.astype(np.float32) / (255.0 if im.dtype == np.uint8 else 1.0))
            r = side / im.shape[0]
            self._corners.append((corners + 0.5) * r - 0.5)  # the crop's pixels -> the matched side's

    def detect(self, frame: np.ndarray) -> Detection | None:
        """Place the object in a full grayscale frame [H, W] (uint8): the box of the reference view whose
        affine fit has the most inliers (at least `min_inliers`), or None where no view fits."""
        import cv2

        cfg = self.config
        frame = np.asarray(frame)
        if frame.ndim != 2:
            raise ValueError(f"the detector needs a grayscale frame [H, W], got {frame.shape}")
        h, w = frame.shape
        s = cfg.query_side / max(h, w)
        qw, qh = max(8, int(round(w * s / 8)) * 8), max(8, int(round(h * s / 8)) * 8)
        query = _resize_to(frame, qw, qh).astype(np.float32) / (255.0 if frame.dtype == np.uint8 else 1.0)
        sx, sy = qw / w, qh / h  # frame -> query scale (pixel centres: x_q + 0.5 = s (x + 0.5))
        best = None
        for v, ref in enumerate(self._refs):
            k_ref, k_q, _ = self._match(ref, query)
            if len(k_ref) < cfg.min_inliers:
                continue
            k_full = (k_q + 0.5) / np.array([sx, sy]) - 0.5
            A, inl = cv2.estimateAffine2D(k_ref.astype(np.float64), k_full.astype(np.float64), method=cv2.RANSAC,
                                          ransacReprojThreshold=cfg.ransac_px)
            n_in = 0 if inl is None else int(inl.sum())
            if A is None or n_in < cfg.min_inliers or (best is not None and n_in <= best.inliers):
                continue
            box = _box_of(self._corners[v] @ A[:, :2].T + A[:, 2])
            bw, bh = box[2] - box[0], box[3] - box[1]
            if not (4 <= bw <= 4 * w and 4 <= bh <= 4 * h):  # a degenerate or exploded fit
                continue
            best = Detection(box, v, n_in, int(len(k_ref)))
        return best


def track_box(corners_obj: Float[np.ndarray, "8 3"], T_cam_obj: Float[np.ndarray, "4 4"],
              K_full: Float[np.ndarray, "3 3"]) -> np.ndarray | None:
    """The box [4] int of the object's 3D box corners projected with a pose (the previous frame's estimate);
    None where a corner is at or behind the camera or the box is empty."""
    from onepose_jax.data.crop import box_from_corners
    from onepose_jax.ops.geometry import project, transform_points

    cam = transform_points(np.asarray(T_cam_obj, np.float64), np.asarray(corners_obj, np.float64))
    uv, z = project(np.asarray(K_full, np.float64), cam)
    if np.any(z <= 0) or not np.all(np.isfinite(uv)):
        return None
    box = np.asarray(box_from_corners(uv), np.int64)
    return box if box[2] > box[0] and box[3] > box[1] else None


def reference_views(model, n: int, capture: str | Path | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """`n` evenly spaced reference views of an object model, each (`color/` crop, grayscale uint8; the
    object's 3D box corners [8, 2] projected into that crop with its known pose), from the reference
    sequence(s) the model was reconstructed from: of `capture`, or of the capture its provenance records,
    checked to hold the model's reference images (`sfm.object_model.reference_capture`)."""
    import cv2
    from onepose_jax.data.onepose import read_object
    from onepose_jax.ops.geometry import project, transform_points
    from onepose_jax.sfm.object_model import reference_capture

    where = reference_capture(model, capture, "--crop detect")
    capture_obj = read_object(where)
    box = read_corners(where)
    views = []
    for s in model.provenance.get("config", {}).get("sequences", [0]):
        seq = capture_obj.sequence(int(s))
        views += [(p, K, T) for p, K, T in zip(seq.image_paths, seq.K_crop, seq.T_cam_obj, strict=True)]
    pick = np.unique(np.linspace(0, len(views) - 1, min(n, len(views))).round().astype(int))
    out = []
    for i in pick.tolist():
        path, K, T = views[i]
        im = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise ValueError(f"{path}: reference image cannot be decoded")
        out.append((im, project(K, transform_points(T, box))[0]))
    return out


def read_corners(obj_dir: str | Path) -> np.ndarray:
    """The object's 3D box corners [8, 3] (`box3d_corners.txt` of its object folder)."""
    from onepose_jax.data.onepose import read_box

    return np.asarray(read_box(obj_dir), np.float64).reshape(8, 3)
