"""The matchers of pose estimation: what turns a query image into correspondences.

`Matcher2D3D` is the one interface of every 2D-3D matcher (ours, the SIFT baseline of `eval.sift`, any future
one): `match(image [H, W])` gives (object points [k, 3], query pixels [k, 2] as OpenCV pixel centres) and
`match.batch(images [B, H, W])` a list of those, one per image. `NetMatcher2D3D` is the OnePose++ network
against an object model; `as_matcher_2d3d` gives a plain per-image function the batch method (one image at a
time). `Matcher2D2D` is the interface of the 2D-2D matchers (image0, image1 -> kpts0, kpts1, conf);
`loftr_matcher` wraps a LoFTR network as one (detection, match-quality evaluation, LoFTR training validation).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Matcher2D3D(Protocol):
    """image [H, W] float32 in [0, 1] -> (matched object points [k, 3], matched query pixels [k, 2]); `batch`
    does the same for each of images [B, H, W] (each image's matches are those it gets alone)."""

    #: the side of the square queries it takes (its object model's side), or None where any side goes
    side: int | None

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def batch(self, images: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]: ...


#: a plain per-image 2D-3D matching function (`as_matcher_2d3d` makes it a `Matcher2D3D`)
PerImage = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def resolve_side(model_side: int | None, side: int | None, what: str = "the query side") -> int:
    """The side queries are matched at: the object model's (`model_side`) where `side` is None, `side` where the
    model has none recorded; ValueError naming both where they differ (a query at another scale than the model's
    features gives far worse matches, so it is never matched silently) or where neither is known."""
    from onepose_jax.ops.side import check_side

    if side is None and model_side is None:
        raise ValueError(f"{what} is unknown: the object model records no side; give one")
    if side is not None and model_side is not None and int(side) != int(model_side):
        raise ValueError(f"{what} {side} is not the object model's side {model_side} (the side it was built at); "
                         f"leave it out to match at {model_side}, or rebuild the model at {side}")
    return check_side(model_side if side is None else side, what)


class _PerImage:
    """A per-image function as a `Matcher2D3D` (its `batch` calls it on each image in turn)."""

    def __init__(self, fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], side: int | None = None):
        self._fn = fn
        self.side = side

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._fn(image)

    def batch(self, images: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        return [self._fn(im) for im in np.asarray(images)]


def as_matcher_2d3d(match, side: int | None = None) -> Matcher2D3D:
    """`match` itself where it is a `Matcher2D3D` already, else the per-image function `match` as one (taking
    queries of `side`, None: any)."""
    if isinstance(match, Matcher2D3D):
        return match
    if not callable(match):
        raise TypeError(f"a 2D-3D matcher is a callable image -> (points, pixels), got {type(match).__name__}")
    return _PerImage(match, side)


#: image0, image1 (H, W) float in [0, 1] -> kpts0 (M, 2), kpts1 (M, 2) in pixels (x, y), confidence (M,)
Matcher2D2D = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def _matcher_forward(m, image, kp, dc, df, valid, thr):
    out = m(image, kp, dc, df, valid, thr=thr, conf_matrix=False)  # inference: no matrix out
    return out.mkpts_3d, out.mkpts_query_f, out.mkpts_query_c, out.mconf, out.expec_f[..., 2], out.valid


@dataclass(frozen=True)
class MatchSelection:
    """Which of the network's 2D-3D matches go on to PnP, and in which order.

    keypoints: "fine" (the fine stage's sub-cell positions, the reference's) or "coarse" (the coarse cells'
    positions: the fine stage's ablation); order: "network" (the network's order, the reference's) or "confidence"
    (highest coarse confidence first, for a sampler that can use it); top_k: keep the `top_k` most confident
    matches (None: all); max_std: drop matches whose fine-stage std (the spread of the fine heatmap, in
    normalised window units) exceeds it (None: keep all)."""

    keypoints: Literal["fine", "coarse"] = "fine"
    """fine: the fine stage's positions (the reference's); coarse: the coarse cells' (the fine stage's ablation)"""
    order: Literal["network", "confidence"] = "network"
    """network: the network's order (the reference's); confidence: the most confident first"""
    top_k: int | None = None
    """keep only the top_k most confident matches (None: all)"""
    max_std: float | None = None
    """drop matches whose fine-stage std exceeds this (normalised window units; None: keep all)"""

    def __post_init__(self) -> None:
        if self.keypoints not in ("fine", "coarse") or self.order not in ("network", "confidence"):
            raise ValueError(f"keypoints must be 'fine' or 'coarse' and order 'network' or 'confidence', got {self}")
        if self.top_k is not None and self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")
        if self.max_std is not None and not self.max_std > 0:
            raise ValueError(f"max_std must be > 0, got {self.max_std}")

    def apply(self, pts: np.ndarray, pix_f: np.ndarray, pix_c: np.ndarray, conf: np.ndarray,
              std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The selected (points [k, 3], pixels [k, 2]) of one query's valid matches."""
        keep = np.ones(len(pts), bool) if self.max_std is None else std <= self.max_std
        rows = np.flatnonzero(keep)
        if self.order == "confidence" or self.top_k is not None:
            rows = rows[np.argsort(-conf[rows], kind="stable")]
            if self.top_k is not None:
                rows = rows[:self.top_k]
            if self.order == "network":
                rows = np.sort(rows)
        pix = pix_f if self.keypoints == "fine" else pix_c
        return pts[rows], pix[rows]


def batch_bucket(n: int, max_batch: int) -> int:
    """Smallest power of two >= n, capped at max_batch (a few compiled batch shapes for any sequence length)."""
    if n < 1 or max_batch < 1:
        raise ValueError(f"need n >= 1 and max_batch >= 1, got n={n}, max_batch={max_batch}")
    b = 1
    while b < n and b < max_batch:
        b *= 2
    return min(b, max_batch)


class NetMatcher2D3D:
    """A `nets.matcher.OnePosePlusMatcher` (eval mode) and an `sfm.ObjectModel` as a `Matcher2D3D`.

    The model's points are padded once (to `size`, default `nets.points.point_bucket`). `match(image)` runs one
    query; `match.batch(images)` runs up to `max_batch` queries per call through the same jitted forward, the
    batch padded to a power of two (`batch_bucket`) by repeating the last image, so a sequence of any length
    compiles at most log2(max_batch) + 1 programs. Each query's matches are those it gets alone (the network
    treats batch rows independently; tests/pose/test_estimate.py checks batched against single). thr: the
    coarse threshold (None = the network config's); select: which matches go on, in which order
    (`MatchSelection`; default: all, as the reference).
    """

    def __init__(self, matcher, model, thr: float | None = None, point_slots: int | None = None,
                 max_batch: int = 4, select: MatchSelection | None = None):
        import jax.numpy as jnp
        from onepose_jax.nets.jitted import bind
        from onepose_jax.nets.points import pad_points

        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        check_features(matcher, model)
        self.matcher, self.thr, self.max_batch = matcher, thr, int(max_batch)
        self.select = MatchSelection() if select is None else select
        self.side = model.side
        # jitted once per structure and input shape, shared by every model; the module graph walked once here
        self._forward = bind(_matcher_forward, matcher, ("thr",))
        self._points = [jnp.asarray(x)[None] for x in pad_points(model.points, model.desc_coarse,
                                                                   model.desc_fine, point_slots)]

    def _run(self, images: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        import jax.numpy as jnp

        b = images.shape[0]
        args = [jnp.broadcast_to(x, (b,) + x.shape[1:]) for x in self._points]
        x = jnp.asarray(images, jnp.float32)[..., None]
        pts, pix_f, pix_c, conf, std, valid = (np.asarray(a) for a in self._forward(x, *args, thr=self.thr))
        return [self.select.apply(pts[i][v], pix_f[i][v], pix_c[i][v], conf[i][v], std[i][v])
                for i, v in enumerate(valid)]

    def _check(self, images: np.ndarray) -> None:
        if images.ndim != 3 or images.shape[1] % 8 or images.shape[2] % 8:
            raise ValueError(f"the matcher needs grayscale images [B, H, W] with sides multiple of 8, "
                             f"got {images.shape}")
        if self.side is not None and images.shape[1:] != (self.side, self.side):
            raise ValueError(f"a query of {images.shape[2]}x{images.shape[1]} px for an object model of side "
                             f"{self.side}: queries are square crops at the model's side (`resolve_side`)")

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        image = np.asarray(image)
        if image.ndim != 2:
            raise ValueError(f"the matcher needs one grayscale image [H, W], got {image.shape}")
        self._check(image[None])
        return self._run(image[None])[0]

    def batch(self, images: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Matches of each of `images` [B, H, W] (any B >= 1), in `max_batch`-sized padded calls."""
        images = np.asarray(images)
        self._check(images)
        out: list[tuple[np.ndarray, np.ndarray]] = []
        for start in range(0, len(images), self.max_batch):
            chunk = images[start:start + self.max_batch]
            b = batch_bucket(len(chunk), self.max_batch)
            padded = np.concatenate([chunk, np.repeat(chunk[-1:], b - len(chunk), axis=0)])
            out += self._run(padded)[:len(chunk)]
        return out


def matcher_2d3d(matcher, model, thr: float | None = None, point_slots: int | None = None,
                 max_batch: int = 4, select: MatchSelection | None = None) -> NetMatcher2D3D:
    """`NetMatcher2D3D(matcher, model, thr, point_slots, max_batch, select)`: the OnePose++ matcher as a
    `Matcher2D3D`."""
    return NetMatcher2D3D(matcher, model, thr, point_slots, max_batch, select)


def check_features(matcher, model) -> None:
    """ValueError where an object model's point features cannot feed `matcher`: their widths (coarse, fine)
    differ from the matcher's backbone's, which means the model was built with another network's features
    (its provenance names the weights and the backbone config)."""
    cfg = matcher.config
    want = (cfg.backbone.coarse_dim, cfg.backbone.fine_dim)
    have = (int(model.desc_coarse.shape[1]), int(model.desc_fine.shape[1]))
    if want != have:
        built = model.provenance.get("weights") or "unrecorded weights"
        raise ValueError(f"the object model's point features are {have[0]} (coarse) and {have[1]} (fine) wide, "
                         f"the matcher takes {want[0]} and {want[1]}: the model was built with other features "
                         f"({built}); rebuild it with the LoFTR whose backbone the matcher was trained with")



def _loftr_forward(m, a, b, thr):
    out = m(a, b, thr=thr)
    return out.mkpts0_f, out.mkpts1_f, out.mconf, out.valid


def loftr_matcher(model, thr: float | None = None) -> Matcher2D2D:
    """A `nets.loftr.LoFTR` model (eval mode) as a `Matcher2D2D`: one pair per call, fine matches `mkpts0_f` /
    `mkpts1_f` of the valid rows, conf = mconf; thr: coarse match threshold (None = the model config's);
    image sides must be multiples of 8. The jitted forward's programs are shared by every model of the same
    structure, image size and threshold (validation during training does not recompile at each call). Each call
    reads the model's weights as they are then; its mode is the one at creation (`nets.jitted.bind`)."""
    import jax.numpy as jnp
    from onepose_jax.nets.jitted import bind

    forward = bind(_loftr_forward, model, ("thr",))

    def match(image0: np.ndarray, image1: np.ndarray):
        for im in (image0, image1):
            if im.ndim != 2 or im.shape[0] % 8 or im.shape[1] % 8:
                raise ValueError(f"LoFTR needs grayscale images with sides multiple of 8, got {im.shape}")
        a = jnp.asarray(image0, jnp.float32)[None, :, :, None]
        b = jnp.asarray(image1, jnp.float32)[None, :, :, None]
        k0, k1, conf, valid = (np.asarray(x)[0] for x in forward(a, b, thr=thr))
        return k0[valid], k1[valid], conf[valid]

    return match

