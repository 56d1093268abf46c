"""LINEMOD in the layout written by the reference's converter (``parse_lm_real_data.py``, SPEC 4).

```
<0801-lm1-others>/box3d_corners.txt, model_eval.ply (vertices in m), diameter.txt (m)
                  lm1-1/ (mapping, GT boxes)  lm1-2/ (test, GT boxes)  lm1-3/ (test, YOLOv5 boxes)
                      color/ (256x256 crops)  color_full/  intrin_ba/ (crop K)  intrin/ (full K)  poses_ba/
```
``convert_linemod_sequence`` writes that layout from the CDPN LINEMOD files (``<id>-color.png``,
``<id>-pose.txt`` [R|t] in m, ``<id>-box.txt`` x0 y0 w h) with the reference's crop (box + 30 % per side,
256x256). Poses are written 4x4 (the reference copies the 3x4 files; the reader accepts both).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from onepose_jax.data import onepose as op
from onepose_jax.data.crop import LINEMOD_CROP, LINEMOD_EXPAND, crop_linemod

#: Full-image intrinsics of LINEMOD (fixed in ``parse_lm_real_data.py``).
LINEMOD_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
#: Object folders evaluated with ADD-S (eggbox, glue), as ``metric_utils.py`` decides from the path.
SYMMETRIC_PREFIXES = ("0810", "0811")


@dataclass(frozen=True, eq=False)
class LinemodObject:
    """A converted LINEMOD object: box corners [8, 3] (m), model vertices [V, 3] (m), diameter (m),
    whether ADD-S applies, and its sequence folders in natural order (reference: first maps, last is tested)."""

    path: Path
    box_corners: np.ndarray
    model_points: np.ndarray
    diameter: float
    symmetric: bool
    sequence_dirs: tuple[Path, ...]

    @property
    def lm_id(self) -> int | None:
        """LINEMOD object id parsed from the folder name (``08xx-lm<id>-others``)."""
        m = re.search(r"-lm(\d+)-", self.path.name + "-")
        return int(m.group(1)) if m else None

    def sequence(self, i: int, **kwargs) -> op.Sequence:
        """The i-th sequence (negative counts from the end); LINEMOD's 3x4 pose files are accepted."""
        return op.read_sequence(self.sequence_dirs[i], accept_3x4_poses=True, **kwargs)


def load_model_points(path: str | Path) -> np.ndarray:
    """All vertices [V, 3] float64 of a PLY/OBJ mesh or point cloud (trimesh, no processing or merging)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise op.CaptureError(f"{path}: missing model file")
    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many types for malformed files
        raise op.CaptureError(f"{path}: cannot read model: {e}") from None
    if isinstance(geom, trimesh.Scene):
        parts = [np.asarray(g.vertices) for g in geom.geometry.values() if hasattr(g, "vertices")]
        verts = np.concatenate(parts) if parts else np.zeros((0, 3))
    else:
        verts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))))
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) == 0:
        raise op.CaptureError(f"{path}: model has no vertices")
    return verts.astype(np.float64)


def read_diameter(path: str | Path) -> float:
    """Object diameter (m) from ``diameter.txt`` (one number)."""
    path = Path(path)
    try:
        d = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except (OSError, ValueError) as e:
        raise op.CaptureError(f"{path}: cannot read diameter: {e}") from None
    if d.shape != (1,) or not np.isfinite(d[0]) or d[0] <= 0:
        raise op.CaptureError(f"{path}: diameter must be one positive number, got {d.tolist()}")
    return float(d[0])


def read_linemod_object(obj_dir: str | Path, *, check_units: bool = True, symmetric: bool | None = None
                        ) -> LinemodObject:
    """Read a converted LINEMOD object folder.

    check_units: the model's bounding box must agree with the diameter (max side <= diameter <= diagonal,
    10 % slack), which catches a model left in millimetres. symmetric: override the 0810/0811 rule.
    """
    obj = Path(obj_dir)
    cap = op.read_object(obj)
    pts = load_model_points(obj / "model_eval.ply")
    diameter = read_diameter(obj / "diameter.txt")
    if check_units:
        ext = pts.max(0) - pts.min(0)
        if not (ext.max() <= 1.1 * diameter and diameter <= 1.1 * np.linalg.norm(ext)):
            raise op.CaptureError(
                f"{obj / 'model_eval.ply'}: model extents {np.round(ext, 4).tolist()} do not fit the diameter "
                f"{diameter:.4g} m of diameter.txt (units differ? both must be metres)")
    sym = obj.name.split("-")[0] in SYMMETRIC_PREFIXES if symmetric is None else symmetric
    return LinemodObject(obj, cap.box_corners, pts, diameter, sym, cap.sequence_dirs)


def linemod_box_corners(size_xyz_m: np.ndarray) -> np.ndarray:
    """Box corners [8, 3] (m) from models_info sizes, in the LINEMOD converter's order (not get_bbox3d's):
    x = -,-,-,-,+,+,+,+; y = -,-,+,+,-,-,+,+; z = -,+,+,-,-,+,+,-."""
    s = np.asarray(size_xyz_m, dtype=np.float64).reshape(3) * 0.5
    signs = np.array([[-1, -1, -1], [-1, -1, 1], [-1, 1, 1], [-1, 1, -1],
                      [1, -1, -1], [1, -1, 1], [1, 1, 1], [1, 1, -1]], dtype=np.float64)
    return signs * s


def yolo_box_xywh(label_file: str | Path, image_hw: tuple[int, int]) -> np.ndarray:
    """Pixel box (x0, y0, w, h) from a YOLOv5 label file (cls, xc, yc, w, h[, col5] normalised), as the reference:
    with several rows the one with the lowest column 5, then ``int()`` of each pixel value."""
    path = Path(label_file)
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as e:
        raise op.CaptureError(f"{path}: cannot read YOLO labels: {e}") from None
    if rows.size == 0 or rows.shape[1] < 5:
        raise op.CaptureError(f"{path}: no detection row (class, xc, yc, w, h)")
    if len(rows) > 1:
        if rows.shape[1] < 6:
            raise op.CaptureError(f"{path}: several detections but no column 5 to choose one")
        rows = rows[np.argsort(rows[:, 5])[:1]]
    xc, yc, w, h = rows[0, 1:5]
    img_h, img_w = image_hw
    return np.array([int((xc - w / 2) * img_w), int((yc - h / 2) * img_h), int(w * img_w), int(h * img_h)],
                    dtype=np.float64)


def convert_linemod_sequence(src_dir: str | Path, out_seq_dir: str | Path, *, K: np.ndarray = LINEMOD_K,
                             yolo_labels: str | Path | None = None, crop_size: int = LINEMOD_CROP,
                             expand: float = LINEMOD_EXPAND) -> op.Sequence:
    """Convert one CDPN LINEMOD image folder (``<id>-color.png``, ``<id>-pose.txt``, ``<id>-box.txt``).

    Boxes: the GT ``-box.txt`` files, or YOLOv5 labels ``<yolo_labels>/<id>.txt`` when given. Frames are
    numbered 0..n-1 in natural order of the ids (the reference numbers them in ``glob`` order, which depends
    on the file system); ``source_names.txt`` lists "frame id" pairs. Returns the sequence read back.
    """
    src, out = Path(src_dir), Path(out_seq_dir)
    ids = op.natural_sorted(p.name[: -len("-color.png")] for p in src.glob("*-color.png"))
    if not ids:
        raise op.CaptureError(f"{src}: no *-color.png images")
    K = op.check_intrinsics(K, "K")
    for i, dataset_id in enumerate(ids):
        img_path = src / f"{dataset_id}-color.png"
        image = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        if image is None:
            raise op.CaptureError(f"{img_path}: image cannot be decoded")
        pose_path = src / f"{dataset_id}-pose.txt"
        if not pose_path.is_file():
            raise op.CaptureError(f"{pose_path}: missing pose file")
        pose = np.loadtxt(pose_path, dtype=np.float64, ndmin=2)
        if pose.shape == (3, 4):
            pose = np.concatenate([pose, [[0.0, 0.0, 0.0, 1.0]]])
        pose = op.check_pose(pose, pose_path)
        if yolo_labels is not None:
            xywh = yolo_box_xywh(Path(yolo_labels) / f"{dataset_id}.txt", image.shape[:2])
        else:
            box_path = src / f"{dataset_id}-box.txt"
            try:
                xywh = np.loadtxt(box_path, dtype=np.float64).reshape(-1)
            except (OSError, ValueError) as e:
                raise op.CaptureError(f"{box_path}: cannot read box: {e}") from None
            if xywh.shape != (4,):
                raise op.CaptureError(f"{box_path}: box must be 4 numbers x0 y0 w h, got {xywh.tolist()}")
        bc = crop_linemod(xywh, crop_size, expand)
        op.write_frame(out, i, bc.image(image), bc.intrinsics(K), pose, image_full=image, K_full=K)
    op.atomic_write_bytes(out / "source_names.txt", "".join(f"{i} {n}\n" for i, n in enumerate(ids)).encode())
    return op.read_sequence(out)
