"""ResNet-FPN backbone: shapes, input checks, exact align_corners upsampling, parity with the fixtures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets.backbone import ResNetFPN, upsample2x_align_corners
from onepose_jax.nets.configs import BackboneConfig

from ._load import Fixture, build_loaded, fixture_config, fixture_state_dict, nchw_to_nhwc, numpy_init

SMALL = BackboneConfig(8, (8, 12, 16))


def _backbone_from_fixture(parity_dir, name: str, cfg_path) -> ResNetFPN:
    sd = fixture_state_dict(parity_dir / f"{name}_weights.npz")
    sd = {k[len("backbone."):]: v for k, v in sd.items() if k.startswith("backbone.")}
    rf = cfg_path(fixture_config(parity_dir / f"{name}_weights.npz"))
    return build_loaded(ResNetFPN, BackboneConfig(rf["initial_dim"], tuple(rf["block_dims"])), sd)


def _onepose_rf(cfg):
    return cfg["loftr_backbone"]["resnetfpn"]


def _loftr_rf(cfg):
    return cfg["resnetfpn"]


def test_shapes_and_nonsquare():
    model = numpy_init(ResNetFPN, SMALL)
    coarse, fine = nnx.jit(lambda m, x: m(x))(model, jnp.zeros((2, 40, 64, 1)))
    assert coarse.shape == (2, 5, 8, 16)
    assert fine.shape == (2, 20, 32, 8)


@pytest.mark.parametrize(
    "shape, words",
    [((40, 64, 1), "rank"), ((1, 40, 64, 3), "1 channel"), ((1, 44, 64, 1), "multiples of 8"), ((1, 40, 60, 1), "multiples of 8")],
)
def test_bad_images_raise(shape, words):
    model = nnx.eval_shape(lambda: ResNetFPN(SMALL, rngs=nnx.Rngs(0)))  # the check runs before any compute
    with pytest.raises(ValueError, match=words):
        model(jnp.zeros(shape))


def test_upsample_matches_closed_form():
    # align_corners=True: output index i samples source i*(n-1)/(2n-1); checked against a float64 numpy loop.
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, 3, 5, 2)).astype(np.float32)
    ours = np.asarray(upsample2x_align_corners(jnp.asarray(x)))
    ref = np.zeros((1, 6, 10, 2))
    def taps(i, n_in, n_out):
        s = i * (n_in - 1) / (n_out - 1)
        i0 = int(np.floor(s))
        return i0, min(i0 + 1, n_in - 1), s - i0

    for i in range(6):
        y0, y1, ly = taps(i, 3, 6)
        for j in range(10):
            x0, x1, lx = taps(j, 5, 10)
            top = (1 - lx) * x[0, y0, x0] + lx * x[0, y0, x1]
            bottom = (1 - lx) * x[0, y1, x0] + lx * x[0, y1, x1]
            ref[0, i, j] = (1 - ly) * top + ly * bottom
    np.testing.assert_allclose(ours, ref, atol=1e-6)
    # corners are copied exactly
    np.testing.assert_array_equal(ours[0, [0, -1]][:, [0, -1]], x[0, [0, -1]][:, [0, -1]])


def test_training_mode_uses_batch_statistics():
    model = numpy_init(ResNetFPN, SMALL)
    x = jax.random.uniform(jax.random.key(1), (2, 16, 24, 1))
    eval_run = nnx.jit(lambda m, x: m.internals(x))
    train_run = nnx.jit(lambda m, x: m.internals(x, use_running_average=False))
    mean_before = np.asarray(model.bn1.mean.get_value()).copy()
    ev = eval_run(model, x)
    np.testing.assert_array_equal(np.asarray(model.bn1.mean.get_value()), mean_before)
    tr = train_run(model, x)
    # bn1 in training mode normalises conv1 by its batch statistics (biased variance), scale 1, bias 0
    c = np.asarray(tr["conv1"], np.float64)
    ref = (c - c.mean((0, 1, 2))) / np.sqrt(c.var((0, 1, 2)) + 1e-5)
    np.testing.assert_allclose(np.asarray(tr["bn1"]), ref, atol=1e-4)
    assert not np.allclose(np.asarray(ev["bn1"]), np.asarray(tr["bn1"]))
    # running mean updated with torch's momentum 0.1
    np.testing.assert_allclose(np.asarray(model.bn1.mean.get_value()), 0.9 * mean_before + 0.1 * c.mean((0, 1, 2)),
                               atol=1e-5)
    # model.train() switches every BatchNorm to batch statistics, model.eval() back
    model.train()
    np.testing.assert_allclose(np.asarray(eval_run(model, x)["bn1"]), ref, atol=1e-4)
    model.eval()
    assert model.bn1.use_running_average and model.layer2[0].downsample[1].use_running_average


@pytest.mark.parametrize("name, rf", [("onepose_small", _onepose_rf), ("loftr_small", _loftr_rf), ("sfmloftr_small", _loftr_rf)])
def test_backbone_parity(parity_dir, name, rf):
    model = _backbone_from_fixture(parity_dir, name, rf)
    fx = Fixture(parity_dir / f"{name}_backbone.npz")
    if "input/query_image" in fx:
        images = fx["input/query_image"]
    else:
        images = np.concatenate([fx["input/image0"], fx["input/image1"]], 0)
    coarse, fine = nnx.jit(lambda m, x: m(x))(model, jnp.asarray(nchw_to_nhwc(images)))
    fx.check("backbone#0.0", coarse, nchw_to_nhwc)
    fx.check("backbone#0.1", fine, nchw_to_nhwc)


def test_backbone_internals_parity(parity_dir):
    model = _backbone_from_fixture(parity_dir, "onepose_small", _onepose_rf)
    fx = Fixture(parity_dir / "onepose_small_backbone_internals.npz")
    out = nnx.jit(lambda m, x: m.internals(x))(model, jnp.asarray(nchw_to_nhwc(fx["input/image"])))  # one compile
    for name in ("conv1", "bn1", "layer1", "layer2", "layer3", "layer2_outconv", "layer2_outconv2", "layer1_outconv"):
        fx.check(f"backbone.{name}#0.0", out[name], nchw_to_nhwc)
    fx.check("backbone#0.0", out["coarse"], nchw_to_nhwc)
    fx.check("backbone#0.1", out["fine"], nchw_to_nhwc)
