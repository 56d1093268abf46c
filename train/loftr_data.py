"""Training pairs for the 2D-2D LoFTR matcher: rendered views with depth, and homography-warped photographs.

Every pair is a pure function of `(source seed, index)` and has one format, whatever its kind, so pairs stack
into batches and `train.supervision.coarse_supervision` computes the GT for all of them unchanged:

    image0, image1   [S, S] float32 grayscale in [0, 1]
    depth0, depth1   [S, S] float32 depth along the optical axis (m for renders), 0 = no depth
    K0, K1           [3, 3] float32 intrinsics of the two images (pixels, OpenCV centres at integers)
    T_cam0_obj, T_cam1_obj  [4, 4] float32 object -> camera
    H_0to1           [3, 3] float32 homography image 0 -> image 1 (homography pairs; zeros for renders)
    is_homography    bool
    name             str, where the pair comes from (not stacked by `load`)

Rendered pairs (`data/synth.py` captures with `depth/`): two frames of one sequence (its scene is rigid in
the object frame) whose relative rotation lies in `[min_deg, max_deg]`, each view either the SfM's
object-centric `color/` crop resized to S or a wider crop of the full frame around the object.
Homography pairs: a square patch of a photograph and its warp by a random homography H, written as an
exactly equivalent planar scene so the depth-based GT applies (`train/homography.py`; its names are
re-exported here).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from onepose_jax.data.crop import (
    box_from_corners,
    crop_affine,
    crop_from_corners,
    crop_image,
    crop_intrinsics,
)
from onepose_jax.data.onepose import COLOR, CaptureError, read_sequence
from onepose_jax.data.synth import DEPTH_SCALE  # depth PNG units per metre, as the renderer writes them
from onepose_jax.train.augment import DEFAULT as DEFAULT_AUGMENT
from onepose_jax.train.augment import AugmentConfig, augment_pair

# train/homography.py holds the homography part; names imported "as" themselves are re-exported from here
from onepose_jax.train.homography import EVAL_PHOTOS as EVAL_PHOTOS
from onepose_jax.train.homography import PLANE_DEPTH as PLANE_DEPTH
from onepose_jax.train.homography import (
    TRAIN_PHOTOS,
    HomographyConfig,
    homography_pair,
    photo_gray,
    warp_antialiased,
)
from onepose_jax.train.homography import homography_to_planar as homography_to_planar
from onepose_jax.train.homography import sample_homography as sample_homography

PAIR_KEYS = ("image0", "image1", "depth0", "depth1", "K0", "K1", "T_cam0_obj", "T_cam1_obj", "H_0to1",
             "is_homography")


@dataclass(frozen=True)
class PairConfig:
    """What pairs to make. size: side S (multiple of `coarse_stride`); min_deg / max_deg: relative rotation
    of rendered pairs; min_overlap: least fraction of coarse grid points with a valid warp, both ways
    (the lower of the two); wide_prob: chance that a rendered view is a wide full-frame crop, whose side is
    the box's larger side times U(wide_margin) and whose centre moves by U(-wide_jitter, wide_jitter) times
    the side; homography_prob: share of homography pairs (1 when there are no captures); max_tries: draws
    before the best pair found is taken; length: examples per epoch (`__len__`); augment: photometric
    augmentation applied in `load` (None = off)."""

    size: int = 256
    min_deg: float = 10.0
    max_deg: float = 60.0
    min_overlap: float = 0.2
    wide_prob: float = 0.5
    wide_margin: tuple[float, float] = (1.3, 2.5)
    wide_jitter: float = 0.1
    homography_prob: float = 0.3
    photos: tuple[str, ...] = TRAIN_PHOTOS
    homography: HomographyConfig = field(default_factory=HomographyConfig)
    coarse_stride: int = 8
    max_tries: int = 12
    length: int = 100_000
    augment: AugmentConfig | None = DEFAULT_AUGMENT

    def __post_init__(self) -> None:
        if self.size < 2 * self.coarse_stride or self.size % self.coarse_stride:
            raise ValueError(f"PairConfig.size must be a multiple of {self.coarse_stride} >= "
                             f"{2 * self.coarse_stride}, got {self.size}")
        if not 0 <= self.min_deg <= self.max_deg <= 180:
            raise ValueError(f"PairConfig needs 0 <= min_deg <= max_deg <= 180, got {self.min_deg}, {self.max_deg}")
        if not (0 <= self.homography_prob <= 1 and 0 <= self.wide_prob <= 1 and 0 <= self.min_overlap <= 1):
            raise ValueError("PairConfig.homography_prob, wide_prob and min_overlap must lie in [0, 1]")
        if self.max_tries < 1 or self.length < 1:
            raise ValueError("PairConfig.max_tries and length must be >= 1")


# ------------------------------------------------------------------------------------------------ geometry


def rotation_angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Relative rotation angle in degrees between poses `T_a` [..., 4, 4] and `T_b` [..., 4, 4]."""
    R = np.einsum("...ij,...kj->...ik", T_a[..., :3, :3], T_b[..., :3, :3])
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def warp_with_depth(kpts0, depth0, K0, K1, T_cam1_cam0, depth1=None, rel_thr: float = 0.2):
    """Warp pixels of view 0 into view 1 with view 0's depth (exact projection, float64 numpy).

    kpts0 [N, 2] (x, y) pixels; depth read at the rounded pixel. depth0 / depth1 [H, W] (0 = none);
    T_cam1_cam0 [4, 4]. Returns (kpts1 [N, 2], valid [N]): valid = depth at kpts0, in front of camera 1 and,
    when `depth1` is given, inside it with `|d1 - z| < rel_thr * d1` (not occluded; d1 read at the rounded
    warped pixel). Invalid points keep whatever their projection gives (NaN where there is no depth).
    """
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    depth0 = np.asarray(depth0)
    h0, w0 = depth0.shape
    ix, iy = np.rint(kpts0[:, 0]).astype(np.int64), np.rint(kpts0[:, 1]).astype(np.int64)
    inside0 = (ix >= 0) & (ix < w0) & (iy >= 0) & (iy < h0)
    d0 = np.where(inside0, depth0[np.clip(iy, 0, h0 - 1), np.clip(ix, 0, w0 - 1)], 0.0).astype(np.float64)
    rays = np.concatenate([kpts0, np.ones_like(kpts0[:, :1])], 1) @ np.linalg.inv(np.asarray(K0, np.float64)).T
    X0 = rays * np.where(d0 > 0, d0, np.nan)[:, None]
    T = np.asarray(T_cam1_cam0, np.float64)
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    uvw = X1 @ np.asarray(K1, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        kpts1 = uvw[:, :2] / uvw[:, 2:3]
        valid = (d0 > 0) & (X1[:, 2] > 0)
    if depth1 is not None:
        depth1 = np.asarray(depth1)
        h1, w1 = depth1.shape
        with np.errstate(invalid="ignore"):
            jx = np.rint(np.nan_to_num(kpts1[:, 0], nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
            jy = np.rint(np.nan_to_num(kpts1[:, 1], nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
        inside1 = (jx >= 0) & (jx < w1) & (jy >= 0) & (jy < h1)
        d1 = np.where(inside1, depth1[np.clip(jy, 0, h1 - 1), np.clip(jx, 0, w1 - 1)], 0.0).astype(np.float64)
        with np.errstate(invalid="ignore"):
            valid &= inside1 & (d1 > 0) & (np.abs(d1 - X1[:, 2]) < rel_thr * d1)
    return kpts1, valid


def relative_transform(T_cam1_obj: np.ndarray, T_cam0_obj: np.ndarray) -> np.ndarray:
    """T_cam1_cam0 [4, 4] = T_cam1_obj @ inv(T_cam0_obj) (float64)."""
    T0 = np.asarray(T_cam0_obj, np.float64)
    inv0 = np.eye(4)
    inv0[:3, :3], inv0[:3, 3] = T0[:3, :3].T, -T0[:3, :3].T @ T0[:3, 3]
    return np.asarray(T_cam1_obj, np.float64) @ inv0


def pair_overlap(pair: dict, stride: int = 8) -> float:
    """Lower of the two fractions of coarse grid points `stride * (col, row)` with a valid, unoccluded warp
    into the other image (image 0 -> 1 and 1 -> 0) of a pair in this module's format."""
    S0, S1 = pair["depth0"].shape, pair["depth1"].shape
    T10 = relative_transform(pair["T_cam1_obj"], pair["T_cam0_obj"])
    fracs = []
    for (d_a, d_b, K_a, K_b, T, hw_b) in ((pair["depth0"], pair["depth1"], pair["K0"], pair["K1"], T10, S1),
                                          (pair["depth1"], pair["depth0"], pair["K1"], pair["K0"],
                                           np.linalg.inv(T10), S0)):
        ys, xs = np.mgrid[0 : d_a.shape[0] : stride, 0 : d_a.shape[1] : stride]
        grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        w, valid = warp_with_depth(grid, d_a, K_a, K_b, T, d_b)
        with np.errstate(invalid="ignore"):
            valid &= (w[:, 0] > 0) & (w[:, 0] < hw_b[1] - 1) & (w[:, 1] > 0) & (w[:, 1] < hw_b[0] - 1)
        fracs.append(float(valid.mean()))
    return min(fracs)


def _finish(pair: dict, name: str) -> dict:
    """Cast a pair to the module's dtypes (float32 arrays, bool flag), keys in PAIR_KEYS order, then name."""
    out = {k: np.asarray(pair[k], np.float32) for k in PAIR_KEYS[:-1]}
    out["is_homography"] = np.asarray(bool(pair["is_homography"]))
    out["name"] = name
    return out


# ----------------------------------------------------------------------------------------- rendered pairs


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


def sequence_dirs(capture_dirs: Sequence[str | Path]) -> list[Path]:
    """Sequence folders of `capture_dirs`: each entry is a sequence (holds `color/`) or an object folder
    (its sequences in natural order)."""
    from onepose_jax.data.onepose import read_object

    out: list[Path] = []
    for d in capture_dirs:
        d = Path(d)
        out.extend([d] if (d / COLOR).is_dir() else read_object(d).sequence_dirs)
    return out


class RenderedViews:
    """Frames of rendered sequences with depth, cut into square training views.

    Each sequence needs `depth/`, `color_full/`, `intrin/` and `reproj_box/` (as `data/synth.py` writes);
    CaptureError names what is missing. The crop style ('reference' leaves the crop black outside the box's
    cut; depth is zeroed there) is read from the object's render.json, 'reference' when absent.
    """

    def __init__(self, capture_dirs: Sequence[str | Path]) -> None:
        self.sequences = []
        self.crop_styles = []
        for p in sequence_dirs(capture_dirs):
            seq = read_sequence(p, extras=("depth",))
            for what, value in (("color_full/", seq.full_image_paths), ("intrin/", seq.K_full),
                                ("reproj_box/", seq.reproj_box)):
                if value is None:
                    raise CaptureError(f"{p}: rendered training views need {what} (write captures with data/synth)")
            meta = p.parent / "render.json"
            style = json.loads(meta.read_text())["config"]["crop_style"] if meta.is_file() else "reference"
            self.sequences.append(seq)
            self.crop_styles.append(style)

    def candidate_pairs(self, min_deg: float, max_deg: float) -> np.ndarray:
        """Directional frame pairs [P, 3] (sequence, i, j), i != j, relative rotation in [min_deg, max_deg]."""
        rows = []
        for s, seq in enumerate(self.sequences):
            ang = rotation_angle_deg(seq.T_cam_obj[:, None], seq.T_cam_obj[None])
            ok = (ang >= min_deg) & (ang <= max_deg)
            np.fill_diagonal(ok, False)
            i, j = np.nonzero(ok)
            rows.append(np.stack([np.full_like(i, s), i, j], 1))
        return np.concatenate(rows) if rows else np.zeros((0, 3), np.int64)

    def view(self, s: int, i: int, size: int, wide: bool, rng: np.random.Generator, config: PairConfig) -> dict:
        """Frame i of sequence s as a [size, size] view: dict image (float32 [0, 1]), depth (m), K, T_cam_obj.

        Object-centric (`wide=False`): the `color/` crop resized to `size` (cv2 area/linear resize, whose
        pixel-centre map `x' = r x + (r - 1) / 2` goes into K), depth = the full-frame depth warped by
        the same full -> view affine with nearest interpolation. Wide: a crop of the full frame around the
        projected box, side = larger box side * U(wide_margin), centre jittered.
        """
        seq = self.sequences[s]
        K_full = seq.K_full[i]
        depth_full = _read_depth(str(seq.extra_paths["depth"][i]))
        if wide:
            x0, y0, x1, y1 = box_from_corners(seq.reproj_box[i])
            side = max(x1 - x0, y1 - y0, 1) * rng.uniform(*config.wide_margin)
            centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2]) + rng.uniform(-1, 1, 2) * config.wide_jitter * side
            A = crop_affine(centre, side, size)
            full = _read_gray(str(seq.full_image_paths[i])).astype(np.float32) / 255.0
            image = warp_antialiased(full, np.concatenate([A, [[0, 0, 1]]]), size)
            depth = crop_image(depth_full, A, size, cv2.INTER_NEAREST)
            K = crop_intrinsics(K_full, A)
        else:
            crop = _read_gray(str(seq.image_paths[i]))
            if crop.shape[0] != crop.shape[1]:
                raise CaptureError(f"{seq.image_paths[i]}: color/ crops must be square, got {crop.shape}")
            r = size / crop.shape[0]
            A_res = np.array([[r, 0, (r - 1) / 2], [0, r, (r - 1) / 2], [0, 0, 1.0]])
            interp = cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR
            image = cv2.resize(crop, (size, size), interpolation=interp).astype(np.float32) / 255.0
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


# ----------------------------------------------------------------------------------------------- the source


class LoftrPairs:
    """Deterministic source of LoFTR training pairs: `pair(index)` is a pure function of (seed, index).

    capture_dirs: rendered object or sequence folders (may be empty: homography pairs only); config:
    PairConfig; seed: the source's seed (pair content). Implements the trainer's `DataSource`
    (`__len__`, `load(indices, seeds)`, augmentation drawn from the per-example seeds) and `batches`.
    """

    def __init__(self, capture_dirs: Sequence[str | Path] = (), config: PairConfig = PairConfig(),
                 seed: int = 0) -> None:
        self.config, self.seed = config, int(seed)
        self.views = RenderedViews(capture_dirs) if capture_dirs else None
        self.candidates = (self.views.candidate_pairs(config.min_deg, config.max_deg) if self.views
                           else np.zeros((0, 3), np.int64))
        if self.views is not None and len(self.candidates) == 0:
            raise ValueError(f"no frame pairs {config.min_deg}-{config.max_deg} degrees apart in "
                             f"{[str(s.path) for s in self.views.sequences]}")
        if not config.photos and (self.views is None or config.homography_prob > 0):
            raise ValueError("homography pairs need at least one photo in PairConfig.photos")

    def __len__(self) -> int:
        return self.config.length

    def pair(self, index: int) -> dict:
        """Pair `index` (>= 0), un-augmented, in the format of the module docstring."""
        if index < 0:
            raise ValueError(f"pair index must be >= 0, got {index}")
        cfg = self.config
        rng = np.random.default_rng([self.seed, int(index)])
        if self.views is None or rng.random() < cfg.homography_prob:
            best, best_ov = None, -1.0
            for _ in range(cfg.max_tries):
                photo = cfg.photos[int(rng.integers(len(cfg.photos)))]
                p = homography_pair(photo_gray(photo), rng, cfg.size, cfg.homography)
                ov = pair_overlap(p, cfg.coarse_stride)
                if ov > best_ov:
                    best, best_ov, name = p, ov, f"photo:{photo}"
                if ov >= cfg.min_overlap:
                    break
            return _finish(best, name)
        best, best_ov = None, -1.0
        for _ in range(cfg.max_tries):
            s, i, j = (int(v) for v in self.candidates[int(rng.integers(len(self.candidates)))])
            wide = rng.random(2) < cfg.wide_prob
            v0 = self.views.view(s, i, cfg.size, bool(wide[0]), rng, cfg)
            v1 = self.views.view(s, j, cfg.size, bool(wide[1]), rng, cfg)
            p = {"image0": v0["image"], "image1": v1["image"], "depth0": v0["depth"], "depth1": v1["depth"],
                 "K0": v0["K"], "K1": v1["K"], "T_cam0_obj": v0["T_cam_obj"], "T_cam1_obj": v1["T_cam_obj"],
                 "H_0to1": np.zeros((3, 3)), "is_homography": False}
            ov = pair_overlap(p, cfg.coarse_stride)
            if ov > best_ov:
                seq = self.views.sequences[s]
                views = "-".join("wide" if w else "crop" for w in wide)
                name = f"{seq.path.parent.name}/{seq.path.name}:{seq.names[i]}-{seq.names[j]}:{views}"
                best, best_ov = p, ov
            if ov >= cfg.min_overlap:
                break
        return _finish(best, name)

    def load(self, indices: np.ndarray, seeds: np.ndarray) -> dict:
        """Pairs `indices` [n] stacked (leading axis n); images augmented with `default_rng(seeds[k])`, [n, 3]."""
        indices, seeds = np.asarray(indices), np.asarray(seeds)
        if indices.ndim != 1 or seeds.shape[:1] != indices.shape:
            raise ValueError(f"load needs indices [n] and seeds [n, k], got {indices.shape} and {seeds.shape}")
        pairs = []
        for idx, sd in zip(indices, seeds, strict=True):
            p = self.pair(int(idx))
            if self.config.augment is not None:
                p["image0"], p["image1"] = augment_pair(p["image0"], p["image1"],
                                                        np.random.default_rng(np.asarray(sd, np.int64).tolist()),
                                                        self.config.augment)
            pairs.append(p)
        return {k: np.stack([p[k] for p in pairs]) for k in PAIR_KEYS}

    def batch(self, seed: int, step: int, batch_size: int) -> dict:
        """The batch of update `step` in the trainer's order (`train.loop.step_indices`), leaves [B, ...]."""
        from onepose_jax.train.loop import step_indices

        idx, seeds = step_indices(seed, step, len(self), batch_size)
        return self.load(idx, seeds)

    def batches(self, seed: int, batch_size: int, start_step: int = 0) -> Iterator[tuple[int, dict]]:
        """Endless `(step, batch)` for steps `start_step, start_step + 1, ...`; each batch a pure function of
        (source seed, `seed`, step), so a resumed run continues with identical data."""
        step = int(start_step)
        while True:
            yield step, self.batch(seed, step, batch_size)
            step += 1
