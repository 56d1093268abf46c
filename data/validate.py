"""Validation of capture inputs (intrinsics, rigid poses, box corners, image files) and natural sort.

Pure numpy (plus a cv2 decode in ``check_image_file``); every error names the file or argument it is about.
``data/onepose.py`` re-exports these names, so ``op.CaptureError``, ``op.check_pose``, ... keep working.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

#: Max |R R^T - I| and |det R - 1| accepted for a rigid pose (float32-saved poses pass; a scaled one does not).
RIGID_TOL = 1e-4


class CaptureError(ValueError):
    """A capture file is missing, unreadable or inconsistent; the message names the file and the problem."""


def natural_key(name: str) -> tuple:
    """Sort key ordering digit runs by value ("2.png" < "10.png"), ties broken by the plain string."""
    parts = re.split(r"(\d+)", name)
    # re.split with one group alternates text, digits, text, ...: position parity gives the type
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts)) + (name,)


def natural_sorted(names: Iterable[str]) -> list[str]:
    """``names`` in natural order."""
    return sorted(names, key=natural_key)


# ----------------------------------------------------------------------------------------------- validation


def _finite_matrix(x: np.ndarray, shape: tuple[int, int], where: str | Path, what: str) -> np.ndarray:
    """``x`` as float64 of ``shape`` with finite entries, else CaptureError naming ``where`` and ``what``."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape != shape:
        raise CaptureError(f"{where}: {what} must be {shape[0]}x{shape[1]}, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise CaptureError(f"{where}: {what} contain non-finite values")
    return x


def check_intrinsics(K: np.ndarray, where: str | Path) -> np.ndarray:
    """K [3, 3] float64 with positive focal lengths and last row (0, 0, 1), else CaptureError naming ``where``."""
    K = _finite_matrix(K, (3, 3), where, "intrinsics")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CaptureError(f"{where}: non-positive focal length fx={K[0, 0]}, fy={K[1, 1]}")
    if np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise CaptureError(f"{where}: not an upper-triangular camera matrix with last row 0 0 1: {K.tolist()}")
    return K


def check_pose(
    T: np.ndarray, where: str | Path, tol: float = RIGID_TOL, *, error: type[ValueError] = CaptureError
) -> np.ndarray:
    """T [4, 4] float64 rigid (orthonormal R, det +1, last row 0 0 0 1), else ``error`` naming ``where``
    (`ops.geometry.assert_rigid`, the one rigidity check, raised as the capture reader's error)."""
    from onepose_jax.ops.geometry import assert_rigid

    return assert_rigid(T, tol=tol, name=str(where), error=error)


def check_box_corners(corners: np.ndarray, where: str | Path) -> np.ndarray:
    """Box corners [8, 3] float64 (finite), else CaptureError naming ``where``."""
    return _finite_matrix(corners, (8, 3), where, "box corners")


_PNG_SIG = b"\x89PNG\r\n\x1a\n"


def check_image_file(path: Path, decode: bool = False) -> None:
    """CaptureError unless ``path`` is a PNG/JPEG (header check, or a full decode when ``decode``)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise CaptureError(f"{path}: cannot read image: {e}") from None
    is_png = head[:8] == _PNG_SIG and head[12:16] == b"IHDR"
    is_jpg = head[:3] == b"\xff\xd8\xff"
    if not (is_png or is_jpg):
        raise CaptureError(f"{path}: not a PNG or JPEG image (bad header)")
    if is_png and (int.from_bytes(head[16:20], "big") == 0 or int.from_bytes(head[20:24], "big") == 0):
        raise CaptureError(f"{path}: PNG header gives an empty image")
    if decode and cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None:
        raise CaptureError(f"{path}: image cannot be decoded (truncated or corrupt)")
