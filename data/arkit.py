"""Import an ARKit-style capture (OnePose Cap app) into the OnePose layout (SPEC 5, ``parse_scanned_data.py``).

A capture folder holds:
```
Frames.m4v (or a folder of frame images)   the video, frame k <-> k-th pose line
ARposes.txt      one line per frame: timestamp, tx, ty, tz, qw, qx, qy, qz   (camera -> world, ARKit axes)
Box.txt          a header line, then: px, py, pz, ex, ey, ez, qw, qx, qy, qz (object box -> world, extents m)
intrinsics.txt   "fx: ..\\nfy: ..\\ncx: ..\\ncy: .." of the full frames (or Frames.txt: per-frame
                 "timestamp, frame, fx, fy, cx, cy" lines, averaged like the reference)
```
Lines that are empty or start with '#' are skipped.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
from jaxtyping import Float
from onepose_jax.data import onepose as op
from onepose_jax.data.crop import ONEPOSE_CROP, crop_from_corners
from onepose_jax.ops.geometry import project_points, quat_wxyz_to_matrix

#: ARKit cameras look down -z with y up; OpenCV looks down +z with y down (``R @ diag(1, -1, -1)``).
ARKIT_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
#: The reference drops a frame whose projected box leaves [-1000, 3000] px (``data_process_anno``).
BOX_RANGE = (-1000.0, 3000.0)


def box_corners_from_extents(extents: Float[np.ndarray, " 3"] | Sequence[float]) -> Float[np.ndarray, "8 3"]:
    """Corners [8, 3] of the box ``±extents/2`` (object frame, m) in the reference's order.

    Order of ``parse_scanned_data.py:get_bbox3d``: y = -, -, -, -, +, +, +, +; within each half
    (x, z) = (-,-), (+,-), (+,+), (-,+).
    """
    e = np.asarray(extents, dtype=np.float64).reshape(-1)
    if e.shape != (3,) or not np.all(np.isfinite(e)) or np.any(e <= 0):
        raise ValueError(f"box extents must be 3 positive numbers, got {extents!r}")
    signs = np.array(
        [[-1, -1, -1], [1, -1, -1], [1, -1, 1], [-1, -1, 1], [-1, 1, -1], [1, 1, -1], [1, 1, 1], [-1, 1, 1]],
        dtype=np.float64,
    )
    return signs * e * 0.5


def _rigid(R: Float[np.ndarray, "3 3"], t: Float[np.ndarray, " 3"] | Sequence[float]) -> Float[np.ndarray, "4 4"]:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _data_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text()
    except OSError as e:
        raise op.CaptureError(f"{path}: cannot read: {e}") from None
    return [(n, s) for n, line in enumerate(text.splitlines(), 1) if (s := line.strip()) and not s.startswith("#")]


def _floats(path: Path, n: int, line: str, count: int | None) -> list[float]:
    try:
        vals = [float(v) for v in line.split(",")]
    except ValueError:
        raise op.CaptureError(f"{path}:{n}: expected comma-separated numbers, got {line!r}") from None
    if count is not None and len(vals) != count:
        raise op.CaptureError(f"{path}:{n}: expected {count} values, got {len(vals)}")
    return vals


def read_arposes(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps [n] and camera -> world poses T_world_cam [n, 4, 4] in OpenCV camera axes from ARposes.txt."""
    path = Path(path)
    rows = [_floats(path, n, s, 8) for n, s in _data_lines(path)]
    if not rows:
        raise op.CaptureError(f"{path}: no poses")
    T = []
    for (n, _), r in zip(_data_lines(path), rows, strict=True):
        try:
            R = quat_wxyz_to_matrix(np.asarray(r[4:8], np.float64))
        except ValueError as e:
            raise op.CaptureError(f"{path}:{n}: {e}") from None
        T.append(_rigid(R @ ARKIT_TO_OPENCV, r[1:4]))
    return np.array([r[0] for r in rows]), np.stack(T)


def read_box_txt(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Object -> world pose T_world_obj [4, 4] and box extents [3] (m) from Box.txt (header line, then data)."""
    path = Path(path)
    lines = _data_lines(path)
    # the reference reads line 1 after a header; accept a file without the header too
    if lines and not _is_numeric_row(lines[0][1]):
        lines = lines[1:]
    if not lines:
        raise op.CaptureError(f"{path}: no box line")
    n, s = lines[0]
    v = _floats(path, n, s, 10)
    if min(v[3:6]) <= 0:
        raise op.CaptureError(f"{path}:{n}: box extents must be positive, got {v[3:6]}")
    try:
        R = quat_wxyz_to_matrix(np.asarray(v[6:10], np.float64))
    except ValueError as e:
        raise op.CaptureError(f"{path}:{n}: {e}") from None
    return _rigid(R, v[0:3]), np.array(v[3:6])


def _is_numeric_row(line: str) -> bool:
    try:
        [float(x) for x in line.split(",")]
    except ValueError:
        return False
    return True


def read_frames_txt(path: str | Path) -> np.ndarray:
    """K [3, 3] from Frames.txt: the mean of columns fx, fy, cx, cy (2..5) over all lines, as the reference."""
    path = Path(path)
    rows = [_floats(path, n, s, None) for n, s in _data_lines(path)]
    if not rows or min(len(r) for r in rows) < 6:
        raise op.CaptureError(f"{path}: expected lines 'timestamp, frame, fx, fy, cx, cy'")
    fx, fy, cx, cy = np.mean(np.array([r[2:6] for r in rows]), axis=0)
    return op.check_intrinsics(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), path)


def read_capture_intrinsics(capture_dir: str | Path) -> np.ndarray:
    """Full-frame K [3, 3] of a capture: intrinsics.txt, else Frames.txt."""
    d = Path(capture_dir)
    if (d / op.INTRINSICS_TXT).is_file():
        return op.read_intrinsics_txt(d / op.INTRINSICS_TXT)
    if (d / "Frames.txt").is_file():
        return read_frames_txt(d / "Frames.txt")
    raise op.CaptureError(f"{d}: missing {op.INTRINSICS_TXT} (or Frames.txt)")


def write_intrinsics_txt(seq_dir: str | Path, K: np.ndarray) -> Path:
    """Write ``intrinsics.txt`` ("fx: ..\\nfy: ..\\ncx: ..\\ncy: ..") of the full frames; returns the path."""
    path = Path(seq_dir) / op.INTRINSICS_TXT
    K = op.check_intrinsics(K, path)
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    op.atomic_write_bytes(path, f"fx: {fx!r}\nfy: {fy!r}\ncx: {cx!r}\ncy: {cy!r}".encode())  # repr: exact
    return path


def iter_frames(source: str | Path) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, BGR image [H, W, 3]) from a video file (cv2.VideoCapture) or a folder of images.

    A folder's images are taken in natural order of their names; frame k is the k-th image.
    """
    src = Path(source)
    if src.is_dir():
        names = op.natural_sorted(p.name for p in src.iterdir() if p.suffix.lower() in op.IMAGE_EXTS)
        if not names:
            raise op.CaptureError(f"{src}: no frame images")
        for k, name in enumerate(names):
            img = cv2.imread(str(src / name), cv2.IMREAD_COLOR)
            if img is None:
                raise op.CaptureError(f"{src / name}: image cannot be decoded")
            yield k, img
        return
    if not src.is_file():
        raise op.CaptureError(f"{src}: missing video or frame folder (pass frames= for a folder of images)")
    cap = cv2.VideoCapture(str(src))
    if not cap.isOpened():
        raise op.CaptureError(f"{src}: cv2.VideoCapture cannot open the video")
    try:
        k = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            yield k, img
            k += 1
    finally:
        cap.release()
    if k == 0:
        raise op.CaptureError(f"{src}: video has no decodable frames")


def write_full_frame(
    seq_dir: Path, name: int | str, image_full: np.ndarray, K_full: np.ndarray, T_cam_obj: np.ndarray,
    box_corners: np.ndarray, crop_size: int = ONEPOSE_CROP, reproj_box: np.ndarray | None = None,
) -> None:
    """Crop a full frame around its projected box (the reference's two stages) and write every file of it.

    image_full [H, W(, 3)], K_full [3, 3], T_cam_obj [4, 4], box_corners [8, 3] object frame;
    reproj_box [8, 2] if already projected.
    """
    if reproj_box is None:
        reproj_box = project_points(K_full, T_cam_obj, box_corners)
    bc = crop_from_corners(reproj_box, crop_size)
    op.write_frame(seq_dir, name, bc.image(image_full), bc.intrinsics(K_full), T_cam_obj,
                   image_full=image_full, K_full=K_full, reproj_box=reproj_box)


def import_arkit(
    capture_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    object_dir: str | Path | None = None,
    frames: str | Path | None = None,
    crop_size: int = ONEPOSE_CROP,
    every: int = 1,
    reference_pose_index: bool = True,
    box_range: tuple[float, float] = BOX_RANGE,
) -> op.Sequence:
    """Write a capture as a OnePose sequence (color/, intrin_ba/, poses_ba/, color_full/, intrin/, reproj_box/).

    capture_dir: the capture folder; out_dir: the sequence folder to write (default: capture_dir, in place as
    the reference); object_dir: where box3d_corners.txt goes (default: out_dir's parent); frames: video file or
    image folder (default: capture_dir/Frames.m4v); every: keep frames whose index is a multiple.
    Pose: ``T_cam_obj = inv(T_world_cam) @ T_world_obj`` (SPEC 5). Frames whose projected box leaves
    ``box_range`` are dropped. ``reference_pose_index=True`` reproduces the reference: a dropped pose line does
    not advance its frame counter, so later poses go to one frame earlier each (the m kept poses land on video
    frames 0..m-1; a warning is issued when this happens); False keeps pose line k with video frame k.
    Returns the sequence read back (validated).
    """
    cap = Path(capture_dir)
    out = Path(out_dir) if out_dir is not None else cap
    obj = Path(object_dir) if object_dir is not None else out.parent
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    K = read_capture_intrinsics(cap)
    _, T_world_cam = read_arposes(cap / "ARposes.txt")
    T_world_obj, extents = read_box_txt(cap / "Box.txt")
    corners = box_corners_from_extents(extents)

    frame_of_pose: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    dropped, shifted = 0, False
    for k, T_wc in enumerate(T_world_cam):
        T = np.linalg.inv(T_wc) @ T_world_obj  # the reference inverts with np.linalg.inv
        uv = project_points(K, T, corners)
        lo, hi = uv.min(0), uv.max(0)
        if not np.all(np.isfinite(uv)) or min(lo) < box_range[0] or max(hi) > box_range[1]:
            dropped += 1
            continue
        frame_of_pose[k - dropped if reference_pose_index else k] = (T, uv)
        shifted |= dropped > 0
    if not frame_of_pose:
        raise op.CaptureError(f"{cap / 'ARposes.txt'}: no pose puts the box inside the image range {box_range}")
    if reference_pose_index and shifted:
        warnings.warn(f"{cap}: {dropped} pose line(s) dropped; with reference_pose_index=True later poses are "
                      "assigned to earlier video frames (the reference's indexing)", stacklevel=2)

    _write_box_checked(obj, corners)
    write_intrinsics_txt(out, K)
    n_written = 0
    for k, image in iter_frames(frames if frames is not None else cap / "Frames.m4v"):
        if k % every or k not in frame_of_pose:
            continue
        T, uv = frame_of_pose[k]
        write_full_frame(out, k, image, K, T, corners, crop_size, reproj_box=uv)
        n_written += 1
    if n_written == 0:
        raise op.CaptureError(f"{cap}: no video frame has a valid pose")
    return op.read_sequence(out)


def _write_box_checked(obj_dir: Path, corners: np.ndarray) -> None:
    """Write the object's box; warn when a different box is already there (another sequence's Box.txt)."""
    path = obj_dir / op.BOX_FILE
    if path.is_file():
        old = op.read_box(obj_dir)
        if not np.allclose(old, corners, rtol=0, atol=1e-6):
            warnings.warn(f"{path}: replacing a different box (max change {np.abs(old - corners).max():.3g} m)",
                          stacklevel=3)
    op.write_box(obj_dir, corners)
