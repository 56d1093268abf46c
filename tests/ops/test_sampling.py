"""Keypoint feature sampling against torch grid_sample and the SfM refine fixture (SPEC 2.4, quirk 10.8)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from onepose_jax.ops.sampling import sample_bilinear, sample_nearest


def _torch_sample(feat_hwc, pts, image_hw, mode):
    """The reference's sample_feature_from_featuremap: coord_normalization(scale=1) then grid_sample."""
    import torch

    fmap = torch.from_numpy(np.ascontiguousarray(feat_hwc.transpose(2, 0, 1)))[None]  # 1 C h w
    k = torch.from_numpy(np.array(pts, dtype=np.float32))[None, :, None, :]  # 1 M 1 2
    k = k - 1 / 2 + 0.5
    k = k / torch.tensor([image_hw[1] - 1, image_hw[0] - 1], dtype=torch.float32)
    k = k * 2 - 1
    out = torch.nn.functional.grid_sample(fmap, k, mode=mode, align_corners=True)  # 1 C M 1
    return out[0, :, :, 0].T.numpy()


def _points(rng, m, image_hw, feat_hw):
    """Random points inside and outside the image, plus exact half-cell ties of the map grid."""
    img_h, img_w = image_hw
    x = rng.uniform(-0.1 * img_w, 1.1 * img_w, m)
    y = rng.uniform(-0.1 * img_h, 1.1 * img_h, m)
    pts = np.stack([x, y], -1)
    # x (w - 1) / (W - 1) = k + 0.5 at these pixels (exact in float32 when the ratio is dyadic-friendly).
    kx = np.arange(feat_hw[1] - 1) + 0.5
    ties = np.stack([kx * (img_w - 1) / (feat_hw[1] - 1), np.full_like(kx, (img_h - 1) / 2)], -1)
    # Coarse grid points + 0.5 (the COLMAP keypoints the SfM feeds).
    gx = np.arange(0, img_w, 8) + 0.5
    grid = np.stack([gx, np.full_like(gx, 4.5)], -1)
    return np.concatenate([pts, ties, grid]).astype(np.float32)


CASES = [((8, 8, 3), (64, 64)), ((5, 7, 4), (40, 56)), ((9, 5, 2), (17, 9)), ((32, 32, 8), (256, 256))]


@pytest.mark.parametrize(("feat_shape", "image_hw"), CASES)
def test_sample_nearest_matches_torch(feat_shape, image_hw):
    pytest.importorskip("torch")
    rng = np.random.default_rng(sum(feat_shape) + sum(image_hw))
    feat = rng.standard_normal(feat_shape).astype(np.float32)
    pts = _points(rng, 50, image_hw, feat_shape[:2])
    ours = np.asarray(jax.jit(sample_nearest, static_argnums=2)(feat, pts, image_hw))
    np.testing.assert_array_equal(ours, _torch_sample(feat, pts, image_hw, "nearest"))


@pytest.mark.parametrize(("feat_shape", "image_hw"), CASES)
def test_sample_bilinear_matches_torch(feat_shape, image_hw):
    pytest.importorskip("torch")
    rng = np.random.default_rng(10 + sum(feat_shape) + sum(image_hw))
    feat = rng.standard_normal(feat_shape).astype(np.float32)
    pts = _points(rng, 50, image_hw, feat_shape[:2])
    ours = np.asarray(jax.jit(sample_bilinear, static_argnums=2)(feat, pts, image_hw))
    np.testing.assert_allclose(ours, _torch_sample(feat, pts, image_hw, "bilinear"), rtol=1e-5, atol=1e-6)


def test_sampling_matches_refine_fixture(parity_dir):
    z = np.load(parity_dir / "sfmloftr_small_refine.npz")
    b = np.load(parity_dir / "sfmloftr_small_backbone.npz")
    coarse = b["backbone#0.0"].transpose(0, 2, 3, 1)  # [2, hc, wc, Cc]: image0, image1
    fine = b["backbone#0.1"].transpose(0, 2, 3, 1)
    image_hw = tuple(b["input/image0"].shape[2:])
    pts = {0: z["refine/data/mkpts0_f"], 1: z["refine/data/mkpts1_f"]}
    for k in (0, 1):
        near = np.asarray(sample_nearest(coarse[k], pts[k], image_hw))
        # Nearest sampling copies map entries: exact.
        np.testing.assert_array_equal(near, z[f"refine/data/feat_coarse_b_{k}"])
        ref = z[f"refine/data/feat_ext{k}"]
        bil = np.asarray(sample_bilinear(fine[k], pts[k], image_hw))
        # Features: 1e-4 relative, atol 1e-5 * max|ref| (README; no fp64_dev recorded for these).
        np.testing.assert_allclose(bil, ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())


def test_nearest_is_rint_not_floor():
    """Quirk 10.8: the cell is rint(x (w-1)/(W-1)), which differs from floor(x / 8) for many points."""
    feat = np.arange(32, dtype=np.float32).reshape(1, 32, 1) * np.ones((32, 1, 1), np.float32)
    x = np.arange(0, 256, 8, dtype=np.float32) + 0.5
    pts = np.stack([x, np.zeros_like(x)], -1)
    cells = np.asarray(sample_nearest(feat, pts, (256, 256)))[:, 0]
    np.testing.assert_array_equal(cells, np.rint(x * 31 / 255))
    assert np.any(cells != np.floor(x / 8))


def test_sampling_outside_gives_zeros_and_vmaps():
    feat = np.ones((4, 4, 2), np.float32)
    pts = np.array([[-30.0, 5.0], [5.0, 100.0], [10.0, 10.0]], np.float32)
    for fn in (sample_nearest, sample_bilinear):
        out = np.asarray(fn(feat, pts, (32, 32)))
        assert np.all(out[:2] == 0) and np.allclose(out[2], 1)
    batched = jax.vmap(lambda f, p: sample_bilinear(f, p, (32, 32)))(
        np.stack([feat, 2 * feat]), np.stack([pts] * 2)
    )
    np.testing.assert_allclose(np.asarray(batched[1, 2]), 2)


@pytest.mark.usefixtures("unchecked")
def test_sampling_shape_errors():
    with pytest.raises(ValueError, match=r"feat must have shape \[h, w, C\]"):
        sample_nearest(jnp.zeros((1, 4, 4, 2)), jnp.zeros((3, 2)), (32, 32))
    with pytest.raises(ValueError, match=r"pts must have shape \[M, 2\]"):
        sample_bilinear(jnp.zeros((4, 4, 2)), jnp.zeros((3, 3)), (32, 32))
    with pytest.raises(ValueError, match="image_hw must be"):
        sample_bilinear(jnp.zeros((4, 4, 2)), jnp.zeros((3, 2)), (32,))
