"""The OnePose capture layout (SPEC 5): atomic writers and validating readers (checks in ``data/validate.py``).

```
<object>/box3d_corners.txt      8x3 box corners in the object frame (m)
<object>/<sequence>/color/<i>.png          crop around the projected box (512x512 OnePose, 256 LINEMOD)
                    intrin_ba/<i>.txt      3x3 K_crop (np.savetxt)
                    poses_ba/<i>.txt       4x4 T_cam_obj, object -> camera, metres
                    [color_full/<i>.png, intrin/<i>.txt (full-image K), reproj_box/<i>.txt (8x2, full image),
                     any per-frame extra folder such as depth/ or mask/]
```
"""

from __future__ import annotations

import io
import os
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from onepose_jax.data.validate import (  # re-exported: the public names of the capture layout
    RIGID_TOL,
    CaptureError,
    check_box_corners,
    check_image_file,
    check_intrinsics,
    check_pose,
    natural_sorted,
)
from onepose_jax.data.validate import natural_key as natural_key  # public, unused here
from onepose_jax.ops.files import atomic_write_bytes  # re-exported: op.atomic_write_bytes

BOX_FILE = "box3d_corners.txt"
COLOR, INTRIN_CROP, POSES = "color", "intrin_ba", "poses_ba"
COLOR_FULL, INTRIN_FULL, REPROJ_BOX = "color_full", "intrin", "reproj_box"
INTRINSICS_TXT = "intrinsics.txt"
IMAGE_EXTS = (".png", ".jpg", ".jpeg")
def _load_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as e:
        raise CaptureError(f"{path}: cannot read {what}: {e}") from None
    if m.shape != shape:
        raise CaptureError(f"{path}: {what} must be {shape[0]}x{shape[1]}, got shape {m.shape}")
    return m


def _load_pose(path: Path, accept_3x4: bool) -> np.ndarray:
    if accept_3x4:
        try:
            m = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except (OSError, ValueError):
            m = None
        if m is not None and m.shape == (3, 4):
            return np.concatenate([m, [[0.0, 0.0, 0.0, 1.0]]])
    return _load_matrix(path, (4, 4), "pose")


# -------------------------------------------------------------------------------------------------- writing


def _atomic_savetxt(path: Path, array: np.ndarray) -> None:
    # np.savetxt's default "%.18e" round-trips float64 exactly
    buf = io.StringIO()
    np.savetxt(buf, np.asarray(array, dtype=np.float64))
    atomic_write_bytes(path, buf.getvalue().encode())


def _atomic_png(path: Path, image: np.ndarray) -> None:
    ok, enc = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: cv2 cannot encode an image of shape {image.shape}, dtype {image.dtype}")
    atomic_write_bytes(path, enc.tobytes())


def _check_image_array(image: np.ndarray, what: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.size == 0 or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise ValueError(f"{what} must be [H, W] or [H, W, 1|3|4], got shape {image.shape}")
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{what} must be uint8 or uint16 for PNG, got {image.dtype}")
    return image


def _frame_name(index: int | str) -> str:
    name = str(index)
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise ValueError(f"frame index must be an int or a plain file stem, got {index!r}")
    return name


def write_box(obj_dir: str | Path, corners: np.ndarray) -> Path:
    """Write ``<obj_dir>/box3d_corners.txt`` from corners [8, 3] (object frame, m); returns the path."""
    path = Path(obj_dir) / BOX_FILE
    _atomic_savetxt(path, check_box_corners(corners, path))
    return path


def _extra_array(value: np.ndarray, where: str) -> np.ndarray:
    value = np.asarray(value)
    if value.dtype == np.bool_:
        value = value.astype(np.uint8) * 255
    return _check_image_array(value, where) if value.dtype in (np.uint8, np.uint16) else value


def write_extra(path: Path, value: np.ndarray) -> Path:
    """Write one extra per-frame array: uint8/uint16 -> PNG, bool -> PNG 0/255, other dtypes -> exact .npy.

    ``path`` is given without suffix; returns the written path.
    """
    value = _extra_array(value, str(path))
    if value.dtype in (np.uint8, np.uint16):
        out = path.with_name(path.name + ".png")
        _atomic_png(out, value)
    else:
        out = path.with_name(path.name + ".npy")
        buf = io.BytesIO()
        np.save(buf, value, allow_pickle=False)
        atomic_write_bytes(out, buf.getvalue())
    return out


def write_frame(
    seq_dir: str | Path,
    index: int | str,
    image_crop: np.ndarray,
    K_crop: np.ndarray,
    T_cam_obj: np.ndarray,
    *,
    image_full: np.ndarray | None = None,
    K_full: np.ndarray | None = None,
    reproj_box: np.ndarray | None = None,
    extras: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Write one frame of a sequence; every file atomically, all inputs validated before anything is written.

    color/<i>.png is written last, so a frame whose image exists is complete (an interrupted write leaves
    extra frames in the other folders, which ``read_sequence`` reports by name).

    image_crop: [h, w(, 3)] uint8/uint16 (3 channels in OpenCV BGR order) -> color/<i>.png;
    K_crop [3, 3] -> intrin_ba/<i>.txt; T_cam_obj [4, 4] object -> camera (m) -> poses_ba/<i>.txt;
    image_full -> color_full/<i>.png; K_full [3, 3] -> intrin/<i>.txt; reproj_box [8, 2] full-image
    pixels -> reproj_box/<i>.txt; extras: folder -> array, written by ``write_extra`` as <folder>/<i>.png|.npy.
    """
    seq = Path(seq_dir)
    name = _frame_name(index)
    image_crop = _check_image_array(image_crop, "image_crop")
    K_crop = check_intrinsics(K_crop, "K_crop")
    T_cam_obj = check_pose(T_cam_obj, "T_cam_obj")
    if image_full is not None:
        image_full = _check_image_array(image_full, "image_full")
    if K_full is not None:
        K_full = check_intrinsics(K_full, "K_full")
    if reproj_box is not None:
        reproj_box = np.asarray(reproj_box, dtype=np.float64)
        if reproj_box.shape != (8, 2):
            raise ValueError(f"reproj_box must be [8, 2], got {reproj_box.shape}")
    reserved = {COLOR, INTRIN_CROP, POSES, COLOR_FULL, INTRIN_FULL, REPROJ_BOX}
    for folder, value in (extras or {}).items():
        if folder in reserved or not re.fullmatch(r"[A-Za-z0-9_\-]+", folder):
            raise ValueError(f"extra folder name {folder!r} is reserved or not a plain folder name")
        _extra_array(value, f"extras[{folder!r}]")

    _atomic_savetxt(seq / INTRIN_CROP / f"{name}.txt", K_crop)
    _atomic_savetxt(seq / POSES / f"{name}.txt", T_cam_obj)
    if image_full is not None:
        _atomic_png(seq / COLOR_FULL / f"{name}.png", image_full)
    if K_full is not None:
        _atomic_savetxt(seq / INTRIN_FULL / f"{name}.txt", K_full)
    if reproj_box is not None:
        _atomic_savetxt(seq / REPROJ_BOX / f"{name}.txt", reproj_box)
    for folder, value in (extras or {}).items():
        write_extra(seq / folder / name, value)
    _atomic_png(seq / COLOR / f"{name}.png", image_crop)


# -------------------------------------------------------------------------------------------------- reading


def read_intrinsics_txt(path: str | Path) -> np.ndarray:
    """K [3, 3] from an ``intrinsics.txt`` with lines ``fx: v``, ``fy: v``, ``cx: v``, ``cy: v``."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise CaptureError(f"{path}: cannot read intrinsics: {e}") from None
    vals: dict[str, float] = {}
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        key, sep, val = line.partition(":")
        try:
            if not sep:
                raise ValueError("no ':'")
            vals[key.strip()] = float(val)
        except ValueError:
            raise CaptureError(f"{path}:{n}: expected 'name: number', got {line!r}") from None
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in vals]
    if missing:
        raise CaptureError(f"{path}: missing {', '.join(missing)}")
    K = np.array([[vals["fx"], 0.0, vals["cx"]], [0.0, vals["fy"], vals["cy"]], [0.0, 0.0, 1.0]])
    return check_intrinsics(K, path)


def _stems(folder: Path, exts: tuple[str, ...]) -> dict[str, Path]:
    return {p.stem: p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts}


def _check_same_frames(names: list[str], folder: Path, found: dict[str, Path], exact: bool) -> None:
    missing = [n for n in names if n not in found]
    extra = natural_sorted(set(found) - set(names)) if exact else []
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing frames {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        if extra:
            parts.append(f"extra frames {extra[:10]}{' ...' if len(extra) > 10 else ''}")
        raise CaptureError(f"{folder}: frame set differs from {COLOR}/: {'; '.join(parts)}")


@dataclass(frozen=True, eq=False)
class Sequence:
    """One sequence of the OnePose layout, frames in natural order.

    names: frame stems; image_paths: color/ crops; K_crop [n, 3, 3]; T_cam_obj [n, 4, 4] (object -> camera, m);
    K_full [n, 3, 3] or None (intrin/, else intrinsics.txt broadcast); full_image_paths (color_full/) or None;
    reproj_box [n, 8, 2] full-image pixels or None; extra_paths: folder -> per-frame files.
    """

    path: Path
    names: tuple[str, ...]
    image_paths: tuple[Path, ...]
    K_crop: np.ndarray
    T_cam_obj: np.ndarray
    K_full: np.ndarray | None = None
    full_image_paths: tuple[Path, ...] | None = None
    reproj_box: np.ndarray | None = None
    extra_paths: dict[str, tuple[Path, ...]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.names)


def read_sequence(
    seq_dir: str | Path,
    *,
    extras: Iterable[str] = (),
    decode_images: bool = False,
    rigid_tol: float = RIGID_TOL,
    accept_3x4_poses: bool = False,
    strict_optional: bool = True,
) -> Sequence:
    """Read and validate a sequence folder; raises CaptureError naming the file and the problem.

    color/, intrin_ba/ and poses_ba/ must hold the same frames. Optional color_full/, intrin/, reproj_box/ and
    the requested ``extras`` folders must hold every frame (they may hold more, e.g. all video frames).
    Images get a header check (a full decode with ``decode_images``). An ``intrin/`` that is the same folder
    as ``intrin_ba/`` or an identical copy of it (the reference's symlink for un-refined captures) is not taken
    as full-image K; ``intrinsics.txt`` is used then, when present.
    ``accept_3x4_poses``: also read [R|t] pose files (LINEMOD's, kept as is by the reference's converter).
    ``strict_optional=False``: an optional folder that lacks frames is ignored with a warning, not an error.
    """
    seq = Path(seq_dir)
    color = seq / COLOR
    if not color.is_dir():
        raise CaptureError(f"{color}: missing image folder")
    images = _stems(color, IMAGE_EXTS)
    if not images:
        raise CaptureError(f"{color}: empty sequence (no .png/.jpg images)")
    names = natural_sorted(images)
    found = {}
    for folder, exts in ((INTRIN_CROP, (".txt",)), (POSES, (".txt",))):
        d = seq / folder
        if not d.is_dir():
            raise CaptureError(f"{d}: missing folder")
        found[folder] = _stems(d, exts)
        _check_same_frames(names, d, found[folder], exact=True)
    for n in names:
        check_image_file(images[n], decode_images)
    K_crop = np.stack([check_intrinsics(_load_matrix(p, (3, 3), "intrinsics"), p)
                       for p in (found[INTRIN_CROP][n] for n in names)])
    T = np.stack([check_pose(_load_pose(p, accept_3x4_poses), p, rigid_tol)
                  for p in (found[POSES][n] for n in names)])

    def optional(folder: str, exts: tuple[str, ...]) -> list[Path] | None:
        d = seq / folder
        if not d.is_dir() or (folder == INTRIN_FULL and os.path.samefile(d, seq / INTRIN_CROP)):
            return None
        f = _stems(d, exts)
        try:
            _check_same_frames(names, d, f, exact=False)
        except CaptureError as e:
            if strict_optional:
                raise
            warnings.warn(f"{e}; ignoring {folder}/", stacklevel=3)
            return None
        return [f[n] for n in names]

    K_full = None
    if (files := optional(INTRIN_FULL, (".txt",))) is not None:
        K_full = np.stack([check_intrinsics(_load_matrix(p, (3, 3), "intrinsics"), p) for p in files])
        if np.array_equal(K_full, K_crop):
            K_full = None  # a copy of intrin_ba/ (the reference's symlink, materialised): not full-frame K
    if K_full is None and (seq / INTRINSICS_TXT).is_file():
        K_full = np.broadcast_to(read_intrinsics_txt(seq / INTRINSICS_TXT), (len(names), 3, 3)).copy()
    if (full_paths := optional(COLOR_FULL, IMAGE_EXTS)) is not None:
        for p in full_paths:
            check_image_file(p, decode_images)
        full_paths = tuple(full_paths)
    reproj = None
    if (files := optional(REPROJ_BOX, (".txt",))) is not None:
        reproj = np.stack([_load_matrix(p, (8, 2), "reprojected box") for p in files])

    extra_paths = {}
    for folder in extras:
        d = seq / folder
        if not d.is_dir():
            raise CaptureError(f"{d}: missing extra folder")
        f = _stems(d, IMAGE_EXTS + (".npy",))
        _check_same_frames(names, d, f, exact=False)
        extra_paths[folder] = tuple(f[n] for n in names)

    return Sequence(seq, tuple(names), tuple(images[n] for n in names), K_crop, T,
                     K_full, full_paths, reproj, extra_paths)


def read_full_frames(seq_dir: str | Path) -> tuple[tuple[str, ...], tuple[Path, ...], np.ndarray]:
    """(frame names, `color_full/` image paths, full-image K [n, 3, 3]) of a sequence: what a capture without
    poses or crops holds (the reference's demo input). K comes from `intrin/<frame>.txt` or, without that
    folder, from `intrinsics.txt`; raises CaptureError naming what is missing."""
    seq = Path(seq_dir)
    d = seq / COLOR_FULL
    images = _stems(d, IMAGE_EXTS) if d.is_dir() else {}
    if not images:
        raise CaptureError(f"{d}: no full frames (missing or empty folder)")
    names = natural_sorted(images)
    if (seq / INTRIN_FULL).is_dir():
        found = _stems(seq / INTRIN_FULL, (".txt",))
        _check_same_frames(names, seq / INTRIN_FULL, found, exact=False)
        K = np.stack([check_intrinsics(_load_matrix(found[n], (3, 3), "intrinsics"), found[n]) for n in names])
    elif (seq / INTRINSICS_TXT).is_file():
        K = np.broadcast_to(read_intrinsics_txt(seq / INTRINSICS_TXT), (len(names), 3, 3)).copy()
    else:
        raise CaptureError(f"{seq}: no full-frame intrinsics ({INTRIN_FULL}/ or {INTRINSICS_TXT})")
    for n in names:
        check_image_file(images[n], False)
    return tuple(names), tuple(images[n] for n in names), K


def read_extra(path: str | Path) -> np.ndarray:
    """Array of one extra per-frame file: PNG read unchanged (uint8/uint16), or .npy."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise CaptureError(f"{path}: cannot read array: {e}") from None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: image cannot be decoded")
    return img


def read_box(obj_dir: str | Path) -> np.ndarray:
    """Box corners [8, 3] from ``<obj_dir>/box3d_corners.txt``."""
    path = Path(obj_dir) / BOX_FILE
    if not path.is_file():
        raise CaptureError(f"{path}: missing box corners file")
    try:
        c = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise CaptureError(f"{path}: cannot read box corners: {e}") from None
    return check_box_corners(c, path)


@dataclass(frozen=True, eq=False)
class ObjectCapture:
    """One object folder: box corners [8, 3] (object frame, m) and its sequence folders in natural order
    (those holding a ``color/`` folder; by convention the first maps, the last is the test sequence)."""

    path: Path
    box_corners: np.ndarray
    sequence_dirs: tuple[Path, ...]

    @property
    def name(self) -> str:
        return self.path.name

    def sequence(self, i: int, **kwargs) -> Sequence:
        """The i-th sequence (negative counts from the end), read by ``read_sequence(**kwargs)``."""
        return read_sequence(self.sequence_dirs[i], **kwargs)


def read_object(obj_dir: str | Path) -> ObjectCapture:
    """Read an object folder: box corners and the natural-sorted sequence folders (sequences are read lazily)."""
    obj = Path(obj_dir)
    if not obj.is_dir():
        raise CaptureError(f"{obj}: object folder does not exist")
    corners = read_box(obj)
    seqs = [p.name for p in obj.iterdir() if p.is_dir() and (p / COLOR).is_dir()]
    if not seqs:
        raise CaptureError(f"{obj}: no sequence folders (subfolders with a {COLOR}/ folder)")
    return ObjectCapture(obj, corners, tuple(obj / s for s in natural_sorted(seqs)))
