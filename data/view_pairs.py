"""A deterministic source of 2D-2D pairs with exact geometry: rendered view pairs and photo homographies.

`ViewPairs(capture_dirs, config, seed).pair(k)` is a pure function of `(seed, k)`: a `data.pair.Pair` that is
either two views of one rendered sequence (its scene is rigid in the object frame) whose relative rotation
lies in `[min_deg, max_deg]` (`ops.geometry.pairs_by_rotation`), each the SfM's object-centric `color/` crop
resized to S or a wider crop of the full frame around the object (`data.views`), or a square patch of a
photograph and its warp by a random homography written as a planar scene (`data.homography`). A pair is
redrawn until enough of it overlaps (`pair_overlap`). The evaluation pair sets (`eval.match_quality`) and the
LoFTR trainer's data (`train.loftr_data.LoftrPairs`, which adds augmentation and batching) both draw from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from onepose_jax.data.homography import TRAIN_PHOTOS, HomographyConfig, homography_pair, photo_gray
from onepose_jax.data.pair import Pair
from onepose_jax.data.views import RenderedViews
from onepose_jax.ops.geometry import invert, pairs_by_rotation, warp_with_depth


@dataclass(frozen=True)
class PairConfig:
    """What pairs to make. size: side S (multiple of `coarse_stride`); min_deg / max_deg: relative rotation
    of rendered pairs; min_overlap: least fraction of coarse grid points with a valid warp, both ways
    (the lower of the two); wide_prob: chance that a rendered view is a wide full-frame crop, whose side is
    the box's larger side times U(wide_margin) and whose centre moves by U(-wide_jitter, wide_jitter) times
    the side; homography_prob: share of homography pairs (1 when there are no captures); max_tries: draws
    before the best pair found is taken; length: examples per epoch (`__len__`)."""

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


def pair_overlap(pair: Pair, stride: int = 8) -> float:
    """Lower of the two fractions of coarse grid points `stride * (col, row)` of one image whose depth warp
    into the other image is valid and seen there (`ops.geometry.warp_with_depth`), image 0 -> 1 and 1 -> 0."""
    T10 = pair.T_cam1_cam0
    fracs = []
    for d_a, d_b, K_a, K_b, T in ((pair.depth0, pair.depth1, pair.K0, pair.K1, T10),
                                  (pair.depth1, pair.depth0, pair.K1, pair.K0, invert(T10))):
        if d_a is None:
            return 0.0
        ys, xs = np.mgrid[0 : d_a.shape[0] : stride, 0 : d_a.shape[1] : stride]
        grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        _, valid = warp_with_depth(grid, d_a, K_a, K_b, T, d_b)
        fracs.append(float(valid.mean()))
    return min(fracs)


class ViewPairs:
    """Deterministic pairs: `pair(index)` is a pure function of (seed, index) (see the module docstring).

    capture_dirs: rendered object or sequence folders (may be empty: homography pairs only); config:
    PairConfig; seed: the source's seed (pair content).
    """

    def __init__(self, capture_dirs: Sequence[str | Path] = (), config: PairConfig = PairConfig(),
                 seed: int = 0) -> None:
        self.config, self.seed = config, int(seed)
        self.views = RenderedViews(capture_dirs) if capture_dirs else None
        rows = []
        for s, seq in enumerate(self.views.sequences if self.views else ()):
            ij = pairs_by_rotation(seq.T_cam_obj, config.min_deg, config.max_deg)
            rows.append(np.concatenate([np.full((len(ij), 1), s), ij], 1))
        self.candidates = np.concatenate(rows) if rows else np.zeros((0, 3), np.int64)  # (sequence, i, j)
        if self.views is not None and len(self.candidates) == 0:
            raise ValueError(f"no frame pairs {config.min_deg}-{config.max_deg} degrees apart in "
                             f"{[str(s.path) for s in self.views.sequences]}")
        if not config.photos and (self.views is None or config.homography_prob > 0):
            raise ValueError("homography pairs need at least one photo in PairConfig.photos")

    def __len__(self) -> int:
        return self.config.length

    def pair(self, index: int) -> Pair:
        """Pair `index` (>= 0), un-augmented."""
        if index < 0:
            raise ValueError(f"pair index must be >= 0, got {index}")
        cfg = self.config
        rng = np.random.default_rng([self.seed, int(index)])
        homography = self.views is None or rng.random() < cfg.homography_prob
        best, best_ov = None, -1.0
        for _ in range(cfg.max_tries):
            p = self._homography_pair(rng) if homography else self._rendered_pair(rng)
            ov = pair_overlap(p, cfg.coarse_stride)
            if ov > best_ov:
                best, best_ov = p, ov
            if ov >= cfg.min_overlap:
                break
        return best

    def _homography_pair(self, rng: np.random.Generator) -> Pair:
        cfg = self.config
        photo = cfg.photos[int(rng.integers(len(cfg.photos)))]
        return homography_pair(photo_gray(photo), rng, cfg.size, cfg.homography, name=f"photo:{photo}")

    def _rendered_pair(self, rng: np.random.Generator) -> Pair:
        cfg = self.config
        s, i, j = (int(v) for v in self.candidates[int(rng.integers(len(self.candidates)))])
        wide = rng.random(2) < cfg.wide_prob
        v0, v1 = (self.views.view(s, k, cfg.size, wide=bool(w), rng=rng, wide_margin=cfg.wide_margin,
                                  wide_jitter=cfg.wide_jitter) for k, w in ((i, wide[0]), (j, wide[1])))
        seq = self.views.sequences[s]
        views = "-".join("wide" if w else "crop" for w in wide)
        return Pair(image0=v0["image"], image1=v1["image"], depth0=v0["depth"], depth1=v1["depth"],
                    K0=v0["K"], K1=v1["K"], T_cam0_obj=v0["T_cam_obj"], T_cam1_obj=v1["T_cam_obj"],
                    name=f"{seq.path.parent.name}/{seq.path.name}:{seq.names[i]}-{seq.names[j]}:{views}")
