"""Import a posed image set given as a COLMAP model plus a 3D box into the OnePose layout.

The model (cameras/images as .bin or .txt, read with pycolmap) gives each registered image its camera and
``cam_from_world``. The object frame is the box's frame: with the box given as 8 corners in model
coordinates the model's world *is* the object frame and ``T_cam_obj = cam_from_world``; with a box pose
(``BoxPose``: centre, extents, rotation in the world) ``T_cam_obj = cam_from_world @ T_world_obj``.
COLMAP's pixel convention (centre of the top-left pixel at (0.5, 0.5)) applies to its keypoints only; its
camera parameters use the same image-plane mapping as OpenCV's K, so K is taken as is.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from onepose_jax.data import onepose as op
from onepose_jax.data.arkit import BOX_RANGE, box_corners_from_extents, write_full_frame
from onepose_jax.data.crop import ONEPOSE_CROP
from onepose_jax.ops.geometry import project_points

#: COLMAP models whose distortion OpenCV's ``cv2.undistort`` models exactly: name -> (k1, k2, p1, p2, ...)
#: built from the model's extra parameters.
_CV2_DIST = {
    "SIMPLE_RADIAL": lambda e: [e[0], 0.0, 0.0, 0.0],
    "RADIAL": lambda e: [e[0], e[1], 0.0, 0.0],
    "OPENCV": lambda e: list(e[:4]),
    "FULL_OPENCV": lambda e: list(e[:8]),  # k1 k2 p1 p2 k3 k4 k5 k6: OpenCV's rational model, same order
}
SOURCE_NAMES = "source_names.txt"


@dataclass(frozen=True, eq=False)
class BoxPose:
    """An object box in model coordinates: centre [3], extents [3] (full side lengths), R_world_obj [3, 3]."""

    center: np.ndarray
    extents: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def T_world_obj(self, scale: float = 1.0) -> np.ndarray:
        """Object -> world [4, 4]; ``scale`` converts model units to metres."""
        R = op.check_pose(np.block([[np.asarray(self.rotation, float), np.zeros((3, 1))],
                                    [np.zeros((1, 3)), np.ones((1, 1))]]), "BoxPose.rotation")[:3, :3]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.asarray(self.center, dtype=np.float64).reshape(3) * scale
        return T


def camera_intrinsics(camera, distortion: Literal["undistort", "ignore", "refuse"]) -> tuple[np.ndarray, list | None]:
    """(K [3, 3], OpenCV distortion coefficients or None) of a pycolmap camera.

    Pinhole models and models whose distortion parameters are all zero give (K, None). Otherwise
    ``undistort`` returns the cv2 coefficients for SIMPLE_RADIAL/RADIAL/OPENCV/FULL_OPENCV and refuses
    other models; ``ignore`` keeps only the pinhole part (approximate); ``refuse`` raises.
    """
    name = camera.model.name
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    extra = [float(camera.params[i]) for i in camera.extra_params_idxs()]
    if not any(extra) or distortion == "ignore":
        return K, None
    where = f"camera {camera.camera_id} ({name}, params {np.round(camera.params, 6).tolist()})"
    if distortion == "refuse":
        raise op.CaptureError(f"{where}: has lens distortion; undistort the images first "
                              "(e.g. COLMAP image_undistorter) or pass distortion='undistort'/'ignore'")
    if distortion != "undistort":
        raise ValueError(f"distortion must be 'undistort', 'ignore' or 'refuse', got {distortion!r}")
    if name not in _CV2_DIST:
        raise op.CaptureError(f"{where}: cannot undistort the {name} model here (supported: "
                              f"{', '.join(_CV2_DIST)}); undistort with COLMAP image_undistorter first")
    return K, _CV2_DIST[name](extra)


def _load_model(model_dir: Path):
    import pycolmap

    if not model_dir.is_dir():
        raise op.CaptureError(f"{model_dir}: COLMAP model folder does not exist")
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError) as e:
        raise op.CaptureError(f"{model_dir}: cannot read COLMAP model: {e}") from None


def _resolve_box(box, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(corners [8, 3] object frame in metres, T_world_obj [4, 4]) from corners, a corners file or a BoxPose."""
    if isinstance(box, BoxPose):
        return box_corners_from_extents(np.asarray(box.extents, dtype=np.float64) * scale), box.T_world_obj(scale)
    if isinstance(box, str | Path):
        path = Path(box)
        try:
            corners = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except (OSError, ValueError) as e:
            raise op.CaptureError(f"{path}: cannot read box corners: {e}") from None
        return op.check_box_corners(corners, path) * scale, np.eye(4)
    return op.check_box_corners(box, "box corners") * scale, np.eye(4)


def import_colmap(
    model_dir: str | Path,
    image_dir: str | Path,
    out_dir: str | Path,
    box: np.ndarray | str | Path | BoxPose,
    *,
    object_dir: str | Path | None = None,
    crop_size: int = ONEPOSE_CROP,
    metres_per_unit: float = 1.0,
    distortion: Literal["undistort", "ignore", "refuse"] = "undistort",
    box_range: tuple[float, float] = BOX_RANGE,
) -> op.Sequence:
    """Write the model's registered images as a OnePose sequence at ``out_dir``; returns it read back.

    box: corners [8, 3] (or a text file of them) in model coordinates, or a BoxPose; metres_per_unit scales
    the model (translations, box) to metres. Frames are named 0..n-1 in natural order of the image names
    (``source_names.txt`` lists "frame name" pairs). Images without a pose, with a box corner behind the
    camera or with the projected box outside ``box_range`` are skipped with a warning. Distorted cameras:
    see ``camera_intrinsics``; undistorted images keep the camera's K and are written as color_full/.
    """
    model_dir, image_dir, out = Path(model_dir), Path(image_dir), Path(out_dir)
    obj = Path(object_dir) if object_dir is not None else out.parent
    if not (np.isfinite(metres_per_unit) and metres_per_unit > 0):
        raise ValueError(f"metres_per_unit must be positive, got {metres_per_unit}")
    corners, T_world_obj = _resolve_box(box, metres_per_unit)
    rec = _load_model(model_dir)
    images = sorted((im for im in rec.images.values()), key=lambda im: op.natural_key(im.name))
    if not images:
        raise op.CaptureError(f"{model_dir}: COLMAP model has no images")
    cams = {cid: camera_intrinsics(cam, distortion) for cid, cam in rec.cameras.items()}

    skipped: list[str] = []
    written: list[str] = []
    for im in images:
        if not im.has_pose:
            skipped.append(f"{im.name} (no pose)")
            continue
        T_cw = np.eye(4)
        T_cw[:3] = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        T_cw[:3, 3] *= metres_per_unit
        T = T_cw @ T_world_obj
        K, dist = cams[im.camera_id]
        z = (T[:3, :3] @ corners.T + T[:3, 3:])[2]
        if np.any(z <= 0):
            skipped.append(f"{im.name} (box behind the camera)")
            continue
        uv = project_points(K, T, corners)
        if uv.min() < box_range[0] or uv.max() > box_range[1]:
            skipped.append(f"{im.name} (projected box outside {box_range})")
            continue
        path = image_dir / im.name
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise op.CaptureError(f"{path}: missing or unreadable image")
        cam = rec.cameras[im.camera_id]
        if image.shape[:2] != (cam.height, cam.width):
            raise op.CaptureError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, camera {cam.camera_id} "
                                  f"is {cam.width}x{cam.height}")
        if dist is not None:
            image = cv2.undistort(image, K, np.asarray(dist, dtype=np.float64))
        write_full_frame(out, len(written), image, K, T, corners, crop_size, reproj_box=uv)
        written.append(im.name)
    if skipped:
        warnings.warn(f"{model_dir}: skipped {len(skipped)} image(s): {'; '.join(skipped[:10])}", stacklevel=2)
    if not written:
        raise op.CaptureError(f"{model_dir}: no usable image (all skipped)")
    op.write_box(obj, corners)
    op.atomic_write_bytes(out / SOURCE_NAMES, "".join(f"{i} {n}\n" for i, n in enumerate(written)).encode())
    return op.read_sequence(out)
