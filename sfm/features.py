"""Point features of an object model: backbone maps of the reference images, sampled at every observation of
a point and averaged over its track (SPEC 2.5: coarse features at the nearest 1/8 cell, fine features
bilinear on the 1/2 map, as the reference's `LoFTR.refine` samples them, quirk 10.8)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Float, Int
from onepose_jax.nets.jitted import bind
from onepose_jax.ops.sampling import sample_bilinear, sample_nearest


def _backbone(model, images):
    return model.backbone(images, True)


def backbone_maps(loftr: nnx.Module, images: Float[np.ndarray, "R H W"], chunk: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Coarse `[R, H/8, W/8, Cc]` and fine `[R, H/2, W/2, Cf]` maps of grayscale images `[R, H, W]` in [0, 1]
    from the backbone of a `nets.loftr.LoFTR` (or any model with a LoFTR-style `backbone`), in eval mode, `chunk`
    images per call (None: all at once; eval-mode BatchNorm: a map does not depend on the images beside it)."""
    loftr.eval()
    images = np.asarray(images, np.float32)
    chunk = max(len(images), 1) if chunk is None else chunk
    run = bind(_backbone, loftr)
    parts = [run(jnp.asarray(images[s:s + chunk])[..., None]) for s in range(0, len(images), chunk)]
    return (np.concatenate([np.asarray(c) for c, _ in parts]), np.concatenate([np.asarray(f) for _, f in parts]))


@functools.partial(jax.jit, static_argnums=3)
def _sample_both(coarse, fine, xy, image_hw):
    return sample_nearest(coarse, xy, image_hw), sample_bilinear(fine, xy, image_hw)


def average_features(
    coarse: Float[np.ndarray, "R hc wc Cc"],
    fine: Float[np.ndarray, "R hf wf Cf"],
    obs_point: Int[np.ndarray, " M"],
    obs_frame: Int[np.ndarray, " M"],
    obs_xy: Float[np.ndarray, "M 2"],
    num_points: int,
    image_hw: tuple[int, int],
) -> tuple[Float[np.ndarray, "N Cc"], Float[np.ndarray, "N Cf"], Int[np.ndarray, " N"]]:
    """Mean coarse and fine feature of each of `num_points` points over its observations.

    Observation m is point `obs_point[m]` seen at pixel `obs_xy[m]` (x, y) of reference image `obs_frame[m]`,
    whose maps are `coarse[r]`, `fine[r]` of an image of size `image_hw`. Returns `(desc_coarse [N, Cc],
    desc_fine [N, Cf], count [N])`; points without observations get zeros and count 0.
    """
    obs_point, obs_frame = np.asarray(obs_point, np.int64), np.asarray(obs_frame, np.int64)
    obs_xy = np.asarray(obs_xy, np.float32)
    sum_c = np.zeros((num_points, coarse.shape[-1]), np.float64)
    sum_f = np.zeros((num_points, fine.shape[-1]), np.float64)
    count = np.bincount(obs_point, minlength=num_points)
    for r in np.unique(obs_frame):
        rows = obs_frame == r
        k = int(rows.sum())
        # rows padded to a power of two: a few compiled samplers serve every frame and object
        xy = np.zeros((max(64, 1 << (k - 1).bit_length()), 2), np.float32)
        xy[:k] = obs_xy[rows]
        c, f = _sample_both(jnp.asarray(coarse[r]), jnp.asarray(fine[r]), jnp.asarray(xy), tuple(image_hw))
        np.add.at(sum_c, obs_point[rows], np.asarray(c)[:k])
        np.add.at(sum_f, obs_point[rows], np.asarray(f)[:k])
    n = np.maximum(count, 1)[:, None]
    return (sum_c / n).astype(np.float32), (sum_f / n).astype(np.float32), count
