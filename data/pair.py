"""The image pair with exact geometry: one typed value for training, evaluation and SfM.

A `Pair` holds two grayscale images, their intrinsics and object -> camera poses, and optionally the depth of
each view and the homography between them:

    image0, image1   [H, W] float32 grayscale in [0, 1] (each view its own size)
    K0, K1           [3, 3] float32 intrinsics (pixels, OpenCV centres at integers)
    T_cam0_obj, T_cam1_obj  [4, 4] float32 rigid object -> camera
    depth0, depth1   [H, W] float32 depth along the optical axis (metres for renders), 0 = no depth; None when
                     the view has no depth map (a real capture; the stereo pair's right view)
    H_0to1           [3, 3] homography image 0 -> image 1 for homography pairs, else None
    name             where the pair comes from ("<object>/<sequence>:<frame>-<frame>:<views>", "photo:<name>")

Construction validates it (`PairError` names the pair and the problem): shapes agree (each depth map has its
image's size), values are finite, poses are rigid, focal lengths positive. `Pair.arrays()` is the fixed-size
form that stacks into training batches (`stack_pairs`, keys `BATCH_KEYS`; absent depth and homography become
zeros, as the trainer's GT treats depth 0 as unknown).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from onepose_jax.ops.geometry import assert_rigid, relative_pose

#: keys of `Pair.arrays()` and of a stacked batch, in this order
BATCH_KEYS = ("image0", "image1", "depth0", "depth1", "K0", "K1", "T_cam0_obj", "T_cam1_obj", "H_0to1",
              "is_homography")


class PairError(ValueError):
    """An inconsistent pair: mismatched sizes, non-finite values, a non-rigid pose (names the pair)."""


def _f32(x) -> np.ndarray:
    return np.asarray(x, np.float32)


@dataclass(frozen=True, eq=False)
class Pair:
    """Two views with exact geometry (see the module docstring); validated at construction."""

    image0: np.ndarray
    image1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T_cam0_obj: np.ndarray
    T_cam1_obj: np.ndarray
    depth0: np.ndarray | None = None
    depth1: np.ndarray | None = None
    H_0to1: np.ndarray | None = None
    name: str = field(default="")

    def __post_init__(self) -> None:
        where = f"pair {self.name!r}" if self.name else "pair"
        put = object.__setattr__  # frozen: normalise the arrays once, here
        for side in ("0", "1"):
            img = _f32(getattr(self, "image" + side))
            if img.ndim != 2 or min(img.shape) < 1:
                raise PairError(f"{where}: image{side} must be a grayscale image [H, W], got shape {img.shape}")
            if not np.all(np.isfinite(img)):
                raise PairError(f"{where}: image{side} has non-finite values")
            put(self, "image" + side, img)
            K = _f32(getattr(self, "K" + side))
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise PairError(f"{where}: K{side} must be finite 3x3 intrinsics with positive focal lengths, "
                                f"got {K.tolist()}")
            put(self, "K" + side, K)
            T = assert_rigid(getattr(self, f"T_cam{side}_obj"), name=f"{where}: T_cam{side}_obj", error=PairError)
            put(self, f"T_cam{side}_obj", _f32(T))
            d = getattr(self, "depth" + side)
            if d is not None:
                d = _f32(d)
                if d.shape != img.shape:
                    raise PairError(f"{where}: depth{side} has shape {d.shape}, image{side} has {img.shape} "
                                    "(a depth map must have its image's size)")
                if not np.all(np.isfinite(d)) or np.any(d < 0):
                    raise PairError(f"{where}: depth{side} must be finite and >= 0 (0 = no depth)")
                put(self, "depth" + side, d)
        if self.H_0to1 is not None:
            H = np.asarray(self.H_0to1, np.float64)
            if H.shape != (3, 3) or not np.all(np.isfinite(H)):
                raise PairError(f"{where}: H_0to1 must be a finite 3x3 homography, got shape {H.shape}")
            put(self, "H_0to1", H)

    @property
    def is_homography(self) -> bool:
        """Whether the pair is a planar homography (its GT is H_0to1)."""
        return self.H_0to1 is not None

    @property
    def T_cam1_cam0(self) -> np.ndarray:
        """Camera 0 -> camera 1, float64 [4, 4]."""
        return relative_pose(self.T_cam1_obj, self.T_cam0_obj)

    def arrays(self) -> dict[str, np.ndarray]:
        """The fixed-size form (`BATCH_KEYS`): float32 arrays, zeros for absent depth and homography."""
        zeros_like = {"depth0": self.image0, "depth1": self.image1}
        out = {}
        for k in BATCH_KEYS[:-1]:
            v = getattr(self, k)
            if v is None:
                v = np.zeros((3, 3)) if k == "H_0to1" else np.zeros_like(zeros_like[k])
            out[k] = _f32(v)
        out["is_homography"] = np.asarray(self.is_homography)
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], name: str = "") -> Pair:
        """Inverse of `arrays()` for one pair (all-zero depth maps read back as depth of zeros, not None)."""
        missing = [k for k in BATCH_KEYS if k not in arrays]
        if missing:
            raise PairError(f"pair {name!r}: missing {missing}")
        return cls(**{k: arrays[k] for k in BATCH_KEYS[:-1] if k != "H_0to1"}, name=name,
                   H_0to1=arrays["H_0to1"] if bool(arrays["is_homography"]) else None)


def stack_pairs(pairs: Sequence[Pair]) -> dict[str, np.ndarray]:
    """A training batch: each of `BATCH_KEYS` stacked over `pairs` (leading axis B; sizes must agree)."""
    if not pairs:
        raise PairError("cannot stack an empty list of pairs")
    rows = [p.arrays() for p in pairs]
    out = {}
    for k in BATCH_KEYS:
        shapes = {r[k].shape for r in rows}
        if len(shapes) > 1:
            raise PairError(f"pairs of different sizes cannot be stacked: {k} has shapes {sorted(shapes)}")
        out[k] = np.stack([r[k] for r in rows])
    return out
