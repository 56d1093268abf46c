"""Square views cut from rendered captures (frames with depth), for 2D-2D pairs and 2D-3D training samples.

A view is one frame of a sequence written by `data/synth.py` (`color/`, `color_full/`, `depth/`, `intrin/`,
`intrin_ba/`, `poses_ba/`, `reproj_box/`), resized or cropped to a square of side `size` with its depth warped
by the same map and its intrinsics updated, so the geometry stays exact (`ops.geometry` applies unchanged).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from onepose_jax.data.crop import (
    box_from_corners,
    crop_affine,
    crop_from_corners,
    crop_image,
    crop_intrinsics,
    resize_square,
)
from onepose_jax.data.homography import warp_antialiased
from onepose_jax.data.onepose import COLOR, CaptureError, read_object, read_sequence
from onepose_jax.data.synth import DEPTH_SCALE  # depth PNG units per metre, as the renderer writes them


@functools.lru_cache(maxsize=256)  # decoded frames: PNG decoding dominates load time
def _read_gray(path: str) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CaptureError(f"{path}: image cannot be decoded")
    img.setflags(write=False)
    return img


@functools.lru_cache(maxsize=256)  # decoded frames: PNG decoding dominates load time
def _read_depth(path: str) -> np.ndarray:
    d = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        raise CaptureError(f"{path}: depth must be a single-channel uint16 PNG (0.1 mm units)")
    d.setflags(write=False)
    return d


def _render_config(meta: Path) -> dict:
    try:
        config = json.loads(meta.read_text())["config"]
    except (ValueError, KeyError, TypeError) as err:
        raise CaptureError(f"{meta}: not a render.json written by data/synth ({err})") from err
    if not isinstance(config, dict):
        raise CaptureError(f"{meta}: 'config' must be an object")
    return config


def _verify_frames(seq, crop_size: int | None, meta: Path) -> None:
    """Decode every frame of `seq` once: CaptureError naming the file that is truncated, of the wrong kind,
    or of a size that disagrees with its frame (square crops of render.json's crop_size, whose K_crop was
    made for that size; depth the size of its full frame)."""
    for i in range(len(seq.names)):
        crop = _read_gray(str(seq.image_paths[i]))
        if crop.shape[0] != crop.shape[1]:
            raise CaptureError(f"{seq.image_paths[i]}: color/ crops must be square, got {crop.shape[1]}x{crop.shape[0]}")
        if crop_size is not None and crop.shape[0] != crop_size:
            raise CaptureError(f"{seq.image_paths[i]}: crop is {crop.shape[1]}x{crop.shape[0]} but {meta} records "
                               f"crop_size {crop_size} (its intrin_ba/ K is for that size)")
        full = _read_gray(str(seq.full_image_paths[i]))
        depth = _read_depth(str(seq.extra_paths["depth"][i]))
        if depth.shape != full.shape:
            raise CaptureError(f"{seq.extra_paths['depth'][i]}: depth is {depth.shape[1]}x{depth.shape[0]} but "
                               f"its frame {seq.full_image_paths[i]} is {full.shape[1]}x{full.shape[0]}")


def sequence_dirs(capture_dirs: Sequence[str | Path]) -> list[Path]:
    """Sequence folders of `capture_dirs`: each entry is a sequence (holds `color/`) or an object folder
    (its sequences in natural order)."""
    out: list[Path] = []
    for d in capture_dirs:
        d = Path(d)
        out.extend([d] if (d / COLOR).is_dir() else read_object(d).sequence_dirs)
    return out


class RenderedViews:
    """Frames of rendered sequences with depth, cut into square training views.

    Each sequence needs `depth/`, `color_full/`, `intrin/` and `reproj_box/` (as `data/synth.py` writes);
    CaptureError names what is missing. With `verify` (the default) every crop, full frame and depth map is
    decoded once here and their sizes checked against each other, so a truncated file or a depth map of
    another size fails before any compile or training step, naming the file. The crop style ('reference' leaves the crop black outside the box's
    cut; depth is zeroed there) is read from the object's render.json, 'reference' when absent.
    """

    def __init__(self, capture_dirs: Sequence[str | Path], verify: bool = True) -> None:
        self.sequences = []
        self.crop_styles = []
        for p in sequence_dirs(capture_dirs):
            seq = read_sequence(p, extras=("depth",))
            for what, value in (("color_full/", seq.full_image_paths), ("intrin/", seq.K_full),
                                ("reproj_box/", seq.reproj_box)):
                if value is None:
                    raise CaptureError(f"{p}: rendered training views need {what} (write captures with data/synth)")
            meta = p.parent / "render.json"
            config = _render_config(meta) if meta.is_file() else {}
            style = config.get("crop_style", "reference")
            if verify:
                _verify_frames(seq, config.get("crop_size"), meta)
            self.sequences.append(seq)
            self.crop_styles.append(style)

    def view(self, s: int, i: int, size: int, *, wide: bool = False, rng: np.random.Generator | None = None,
             wide_margin: tuple[float, float] = (1.3, 2.5), wide_jitter: float = 0.1) -> dict:
        """Frame i of sequence s as a [size, size] view: dict image (float32 [0, 1]), depth (m), K, T_cam_obj.

        Object-centric (`wide=False`): the `color/` crop resized to `size` (cv2 area/linear resize, whose
        pixel-centre map `x' = r x + (r - 1) / 2` goes into K), depth = the full-frame depth warped by
        the same full -> view affine with nearest interpolation. Wide: a crop of the full frame around the
        projected box, side = larger box side * U(wide_margin), centre jittered.
        """
        if wide and rng is None:
            raise ValueError("a wide view draws its crop: pass rng")
        seq = self.sequences[s]
        K_full = seq.K_full[i]
        depth_full = _read_depth(str(seq.extra_paths["depth"][i]))
        if wide:
            x0, y0, x1, y1 = box_from_corners(seq.reproj_box[i])
            side = max(x1 - x0, y1 - y0, 1) * rng.uniform(*wide_margin)
            centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2]) + rng.uniform(-1, 1, 2) * wide_jitter * side
            A = crop_affine(centre, side, size)
            full = _read_gray(str(seq.full_image_paths[i])).astype(np.float32) / 255.0
            image = warp_antialiased(full, np.concatenate([A, [[0, 0, 1]]]), size)
            depth = crop_image(depth_full, A, size, cv2.INTER_NEAREST)
            K = crop_intrinsics(K_full, A)
        else:
            crop = _read_gray(str(seq.image_paths[i]))
            if crop.shape[0] != crop.shape[1]:
                raise CaptureError(f"{seq.image_paths[i]}: color/ crops must be square, got {crop.shape}")
            resized, A_res = resize_square(crop, size)
            image = resized.astype(np.float32) / 255.0
            K = A_res @ seq.K_crop[i]
            A = (K @ np.linalg.inv(K_full))[:2]  # full frame -> view
            depth = crop_image(depth_full, A, size, cv2.INTER_NEAREST)
            if self.crop_styles[s] == "reference":  # black band of the two-stage crop (SPEC 4): no GT there
                h, w = depth_full.shape
                bc = crop_from_corners(seq.reproj_box[i], crop.shape[0])
                filled = bc.image(np.full((h, w), 255, np.uint8), interpolation=cv2.INTER_NEAREST)
                filled = cv2.warpAffine(filled, A_res[:2], (size, size), flags=cv2.INTER_NEAREST)
                depth = np.where(filled > 0, depth, 0)
        return {"image": image, "depth": depth.astype(np.float32) / DEPTH_SCALE, "K": K,
                "T_cam_obj": seq.T_cam_obj[i]}
