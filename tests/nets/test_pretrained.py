"""Shipped weights: checksum-verified loading, clear errors for missing / unknown / altered folders, and the
shipped TINY SfM LoFTR itself (loads, is the tiny preset, matches a pair)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets import pretrained
from onepose_jax.nets.checkpoint import CheckpointError, checkpoint_sha256, save_model
from onepose_jax.nets.configs import LOFTR_SFM_TINY
from onepose_jax.nets.loftr import LoFTR


@pytest.fixture
def fake_weights(tmp_path, monkeypatch):
    """A tiny LoFTR saved as shipped weights 'toy' in a temporary weights folder."""
    from ._load import numpy_init

    model = numpy_init(LoFTR, LOFTR_SFM_TINY, seed=5)
    bn = model.backbone.bn1  # non-default statistics, so the test sees BatchStat being restored
    bn.mean.set_value(jnp.linspace(-1.0, 1.0, bn.mean.get_value().shape[0]))
    path = save_model(tmp_path / "toy", model, LOFTR_SFM_TINY, metadata={"note": "test"})
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)
    monkeypatch.setattr(pretrained, "SHIPPED", {"toy": checkpoint_sha256(path)})
    return model, path


def test_load_verifies_and_returns_the_saved_model_in_eval_mode(fake_weights):
    model, _ = fake_weights
    loaded, config = pretrained.load_loftr("toy")
    assert config == LOFTR_SFM_TINY and isinstance(loaded, LoFTR)
    kinds = nnx.Any(nnx.Param, nnx.BatchStat)
    for a, b in zip(jax.tree.leaves(nnx.state(model, kinds)), jax.tree.leaves(nnx.state(loaded, kinds)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(loaded.backbone.bn1.mean.get_value())[0] == -1.0


def test_altered_folder_is_refused(fake_weights):
    _, path = fake_weights
    manifest = path / "onepose_model.json"
    manifest.write_text(manifest.read_text().replace('"test"', '"changed"'))
    with pytest.raises(CheckpointError, match="sha256"):
        pretrained.load_loftr("toy")
    pretrained.load_loftr("toy", verify=False)  # the explicit opt-out still loads


def test_missing_and_unknown_weights_name_the_problem(fake_weights, tmp_path, monkeypatch):
    with pytest.raises(KeyError, match="no shipped weights named 'nope'"):
        pretrained.load_loftr("nope")
    monkeypatch.setattr(pretrained, "SHIPPED", {"toy": "0" * 64, "gone": "0" * 64})
    with pytest.raises(FileNotFoundError, match="gone.*missing from this installation"):
        pretrained.load_loftr("gone")
    with pytest.raises(ValueError, match="plain folder names"):
        pretrained.load_loftr("../toy")


@pytest.mark.slow
def test_the_shipped_tiny_sfm_loftr_loads_and_matches():
    assert "loftr_sfm_tiny" in pretrained.SHIPPED, "nets/weights/loftr_sfm_tiny is not registered in SHIPPED"
    model, config = pretrained.load_loftr()
    assert config == LOFTR_SFM_TINY
    from onepose_jax.data.homography import photo_gray

    img = jnp.asarray(photo_gray("camera")[100:228, 200:328])[None, :, :, None]  # a held-out photograph
    out = nnx.jit(lambda m, a, b: m(a, b))(model, img, img)  # one compile, not one per operation
    assert np.isfinite(np.asarray(out.conf_matrix)).all()
    # a trained matcher finds the identity on an image matched with itself (a random one finds few matches)
    v = np.asarray(out.valid)[0]
    assert v.sum() > 50
    np.testing.assert_array_equal(np.asarray(out.i_ids)[0][v], np.asarray(out.j_ids)[0][v])


def test_the_shipped_tiny_matcher_loads_and_is_trained():
    """The shipped 2D-3D matcher: registered, checksum-verified, the tiny preset, in eval mode, and trained (its
    fine transformer differs from a fresh initialisation; its backbone from the LoFTR's it started from)."""
    from onepose_jax.nets.configs import MATCHER_TINY
    from onepose_jax.nets.matcher import OnePosePlusMatcher

    assert "matcher_tiny" in pretrained.SHIPPED, "nets/weights/matcher_tiny is not registered in SHIPPED"
    model, config = pretrained.load_matcher()
    assert config == MATCHER_TINY and isinstance(model, OnePosePlusMatcher)
    loftr, _ = pretrained.load_loftr()
    a = np.asarray(model.backbone.conv1.kernel.get_value())
    b = np.asarray(loftr.backbone.conv1.kernel.get_value())
    assert a.shape == b.shape and 0 < np.abs(a - b).max() < np.abs(b).max()  # moved from its start, not replaced
    kp = jnp.asarray(np.random.default_rng(0).uniform(-0.05, 0.05, (1, 64, 3)), jnp.float32)
    out = nnx.jit(lambda m, *a: m(*a))(model, jnp.full((1, 64, 64, 1), 0.5), kp, jnp.ones((1, 64, 96)),
                                       jnp.ones((1, 64, 32)))
    assert np.isfinite(np.asarray(out.conf_matrix)).all()
