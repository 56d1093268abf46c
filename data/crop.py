"""Square crops around the projected object box and their intrinsics, exactly as the reference (SPEC 4).

Pixel convention: OpenCV's, pixel centres at integer coordinates, no +0.5 shift anywhere. The crop is a
similarity ``x_crop = s * (x - c) + out/2`` (``s = out / box_width``), the same map ``cv2.warpAffine``
applies, so projecting with ``K_crop = [A; 0 0 1] @ K`` lands on the same crop pixels as warping the image.

The reference (``parse_scanned_data.py:parse_video``, ``parse_lm_real_data.py``, helpers in
``src/utils/data_utils.py``) crops in two stages: first a scale-1 cut of the integer box ``[x0, y0, x1, y1]``
into a ``(x1-x0) x (y1-y0)`` image (black outside the source image), then a resize of that cut to the square
``out x out`` whose side is the box *width*. So when the box is wider than tall the band above and below the
box is black (not image content), and when it is taller the top and bottom are cut. ``BoxCrop`` reproduces
both stages; the single-warp helpers (``crop_affine`` + ``crop_image``) give the same geometry with image
content in that band.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Crop side of OnePose captures (SPEC 4) and of converted LINEMOD (SPEC 4, ``parse_lm_real_data.py``).
ONEPOSE_CROP = 512
LINEMOD_CROP = 256
#: LINEMOD boxes grow by this fraction of their width/height on each side (``compact_percent``).
LINEMOD_EXPAND = 0.3


def _out_wh(out_size: int | tuple[int, int]) -> tuple[int, int]:
    """(width, height) of an output size given as one int (square) or a (width, height) pair."""
    if np.isscalar(out_size):
        w = h = int(out_size)
    else:
        w, h = (int(v) for v in out_size)
    if w <= 0 or h <= 0:
        raise ValueError(f"output size must be positive, got {out_size}")
    return w, h


def resize_map(r: float) -> np.ndarray:
    """The pixel map [3, 3] of an image resized by the factor r (cv2.resize, pixel centres):
    ``x' = r x + (r - 1) / 2``; a resized image's K is ``resize_map(r) @ K``."""
    return np.array([[r, 0.0, (r - 1) / 2], [0.0, r, (r - 1) / 2], [0.0, 0.0, 1.0]])


def unresize_pixels(xy: np.ndarray, r: float | np.ndarray) -> np.ndarray:
    """Pixels [n, 2] of an image resized by r (one factor, or one per row [n]) mapped back to the image's own
    pixels: the inverse of `resize_map`."""
    r = np.asarray(r, np.float64)
    r = r[:, None] if r.ndim == 1 else r
    return (np.asarray(xy, np.float64) - (r - 1) / 2) / r


def resize_square(image: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """A square image [S, S(, C)] resized to [side, side(, C)] (area interpolation when it shrinks, linear when it
    grows) and the pixel map [3, 3] of the resize (`resize_map`); ValueError for a non-square image."""
    image = np.asarray(image)
    if image.ndim < 2 or image.shape[0] != image.shape[1]:
        raise ValueError(f"a square image is needed, got {image.shape[1]}x{image.shape[0]}")
    r = side / image.shape[0]
    if r == 1:
        return image, np.eye(3)
    out = cv2.resize(image, (side, side), interpolation=cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR)
    return out, resize_map(r)


def box_from_corners(corners_2d: np.ndarray) -> np.ndarray:
    """Integer 2D box of projected 3D-box corners, as the reference computes it.

    corners_2d: [8, 2] (or [n, 2]) pixel coordinates (x, y) in the full image.
    Returns [4] int64 ``(x0, y0, x1, y1)``: min/max of the corners after truncation toward zero
    (the reference reads ``reproj_box/<i>.txt`` with ``.astype(int)``, which truncates, not floors), no margin.
    """
    c = np.asarray(corners_2d, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] == 0:
        raise ValueError(f"corners_2d must be [n, 2], got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("corners_2d contains non-finite values (a corner behind the camera?)")
    ci = np.trunc(c).astype(np.int64)
    return np.concatenate([ci.min(0), ci.max(0)])


def box_crop_from_corners(corners_2d: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and side of the square crop around projected 3D-box corners (SPEC 4).

    corners_2d: [8, 2] full-image pixels. Returns (center [2] float64 (x, y), size = box width in pixels):
    the reference's square has the side of the box *width*, centred on the box centre.
    """
    x0, y0, x1, y1 = box_from_corners(corners_2d)
    return np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0]), float(x1 - x0)


def crop_affine(center: np.ndarray, size: float, out_size: int | tuple[int, int]) -> np.ndarray:
    """Similarity full image -> crop mapping ``center`` to the output centre and ``size`` px to the output width.

    center: [2] (x, y) full-image pixels; size: source width in pixels (> 0); out_size: side or (width, height).
    Returns A [2, 3] float64 with ``x_crop = A @ [x, y, 1]``.

    Built like ``data_utils.get_affine_transform`` (rot 0, no shift): three float32 point pairs (centre,
    centre - (0, size/2), centre - (size/2, size/2)) solved by ``cv2.getAffineTransform``, so the matrix is
    bit-identical to the reference's and ``warpAffine``'s fixed-point rounding picks the same source pixels.
    """
    if not np.isfinite(size) or size <= 0:
        raise ValueError(f"crop size must be a positive width in pixels, got {size} (degenerate box?)")
    c = np.asarray(center, dtype=np.float64).reshape(-1)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ValueError(f"center must be a finite [2] (x, y), got {np.asarray(center)!r}")
    w_out, h_out = _out_wh(out_size)
    # the reference adds in float64 and stores the points in float32 arrays
    src0 = c.astype(np.float32)
    src1 = (c + np.array([0.0, float(size) * -0.5])).astype(np.float32)
    dst0 = np.array([w_out * 0.5, h_out * 0.5], np.float32)
    dst1 = dst0 + np.array([0.0, w_out * -0.5], np.float32)

    def third(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # the point completing a right angle at b: b + rot90(a - b), in float32 like the reference
        d = a - b
        return b + np.array([-d[1], d[0]], dtype=np.float32)

    src = np.stack([src0, src1, third(src0, src1)]).astype(np.float32)
    dst = np.stack([dst0, dst1, third(dst0, dst1)]).astype(np.float32)
    return cv2.getAffineTransform(src, dst).astype(np.float64)


def crop_intrinsics(K: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Intrinsics of a crop: ``[A; 0 0 1] @ K`` (``data_utils.get_K_crop_resize``).

    K: [3, 3] full-image intrinsics; A: [2, 3] full -> crop affine. Returns K_crop [3, 3] float64.
    """
    K = np.asarray(K, dtype=np.float64)
    A = np.asarray(A, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be [3, 3], got {K.shape}")
    if A.shape != (2, 3):
        raise ValueError(f"A must be [2, 3], got {A.shape}")
    return np.concatenate([A, [[0.0, 0.0, 1.0]]]) @ K


def crop_image(
    image: np.ndarray, A: np.ndarray, out_size: int | tuple[int, int], interpolation: int = cv2.INTER_LINEAR
) -> np.ndarray:
    """Warp ``image`` [H, W(, C)] by A [2, 3] into an ``out_size`` image; pixels from outside are black (0).

    Use ``cv2.INTER_NEAREST`` for label images (masks, depth). Returns [h_out, w_out(, C)], image's dtype.
    """
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image must be [H, W] or [H, W, C], got shape {image.shape}")
    w_out, h_out = _out_wh(out_size)
    return cv2.warpAffine(
        image,
        np.asarray(A, dtype=np.float64),
        (w_out, h_out),
        flags=interpolation,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )


@dataclass(frozen=True, eq=False)
class BoxCrop:
    """The reference's two-stage crop of one integer box: cut (scale 1) then resize to a square.

    box: [4] int (x0, y0, x1, y1) in full-image pixels; out_size: crop side.
    A_cut [2, 3]: full -> cut image of size (x1-x0, y1-y0); A_resize [2, 3]: cut -> crop;
    A [2, 3]: full -> crop (their composition, the single-warp equivalent).
    """

    box: np.ndarray
    out_size: int
    A_cut: np.ndarray
    A_resize: np.ndarray

    @property
    def cut_size(self) -> tuple[int, int]:
        """(width, height) of the stage-1 cut."""
        x0, y0, x1, y1 = (int(v) for v in self.box)
        return x1 - x0, y1 - y0

    @property
    def A(self) -> np.ndarray:
        """Full image -> crop affine [2, 3] (composition of both stages)."""
        return self.A_resize @ np.concatenate([self.A_cut, [[0.0, 0.0, 1.0]]])

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        """K_crop [3, 3] from full-image K [3, 3], composed stage by stage like the reference."""
        return crop_intrinsics(crop_intrinsics(K, self.A_cut), self.A_resize)

    def image(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """Crop [out, out(, C)] of a full image [H, W(, C)]: the two reference warps in sequence."""
        cut = crop_image(image, self.A_cut, self.cut_size, interpolation)
        return crop_image(cut, self.A_resize, self.out_size, interpolation)

    def corners_to_crop(self, points_2d: np.ndarray) -> np.ndarray:
        """Map full-image pixels [n, 2] to crop pixels [n, 2]."""
        p = np.asarray(points_2d, dtype=np.float64)
        return p @ self.A[:, :2].T + self.A[:, 2]


def plan_box_crop(box: np.ndarray, out_size: int = ONEPOSE_CROP) -> BoxCrop:
    """Two-stage crop of an integer box [4] (x0, y0, x1, y1) to an ``out_size`` square (SPEC 4).

    Raises ValueError for an empty box (x1 <= x0 or y1 <= y0).
    """
    b = np.asarray(box)
    if b.shape != (4,) or not np.all(np.isfinite(b)) or not np.all(b == np.trunc(b)):
        raise ValueError(f"box must be 4 integers (x0, y0, x1, y1), got {box!r}")
    x0, y0, x1, y1 = (int(v) for v in b)
    w, h = x1 - x0, y1 - y0
    if w <= 0 or h <= 0:
        raise ValueError(f"box {(x0, y0, x1, y1)} is empty (width {w}, height {h})")
    out = int(out_size)
    # stage 1: get_affine_transform(box centre, [w, h], 0, [w, h]) = a pure translation by -(x0, y0)
    A_cut = crop_affine(np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0]), w, (w, h))
    # stage 2: the cut image's box is [0, 0, w, h]: square of side w around its centre -> out x out
    A_resize = crop_affine(np.array([w / 2.0, h / 2.0]), w, out)
    return BoxCrop(np.array([x0, y0, x1, y1], dtype=np.int64), out, A_cut, A_resize)


def crop_from_corners(corners_2d: np.ndarray, out_size: int = ONEPOSE_CROP) -> BoxCrop:
    """Reference crop around projected 3D-box corners [8, 2] (OnePose captures, SPEC 4: no margin, 512)."""
    return plan_box_crop(box_from_corners(corners_2d), out_size)


def linemod_box(box_xywh: np.ndarray, expand: float = LINEMOD_EXPAND) -> np.ndarray:
    """LINEMOD crop box from a detection box ``(x0, y0, w, h)``, grown by ``expand`` of w/h per side.

    Matches ``parse_lm_real_data.py``: the box is cast to int (truncation), each side moves by
    ``int(w * expand)`` / ``int(h * expand)``. Returns [4] int64 (x0, y0, x1, y1).
    """
    b = np.asarray(box_xywh, dtype=np.float64).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b)):
        raise ValueError(f"box_xywh must be 4 finite numbers (x0, y0, w, h), got {box_xywh!r}")
    x0, y0, w, h = (int(v) for v in np.trunc(b))
    dx, dy = int(w * expand), int(h * expand)
    return np.array([x0 - dx, y0 - dy, x0 + w + dx, y0 + h + dy], dtype=np.int64)


def crop_linemod(box_xywh: np.ndarray, out_size: int = LINEMOD_CROP, expand: float = LINEMOD_EXPAND) -> BoxCrop:
    """Reference LINEMOD crop: detection box (x0, y0, w, h) grown 30 % per side, resized to 256x256."""
    return plan_box_crop(linemod_box(box_xywh, expand), out_size)
