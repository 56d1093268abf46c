"""LoFTR parity with kornia's torch LoFTR (random weights, reduced sizes, both PE variants; SPEC 8).

kornia has the official state_dict layout, so its weights load into our LoFTR by the naming rule. Compared:
backbone maps, the coarse confidence matrix (read from kornia's `coarse_matching` inputs by a forward hook),
the match set (identical), fine keypoints (1e-3 px) and confidences, on a non-square shifted pair.
"""

import copy

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets.configs import loftr_config_from_reference
from onepose_jax.nets.loftr import LoFTR

from ._load import KPT_TOL_PX, build_loaded, check_conf

torch = pytest.importorskip("torch")
kornia_loftr = pytest.importorskip("kornia.feature.loftr.loftr")

H, W = 128, 160  # non-square; coarse grid 16 x 20 (12 / 14 matches at thr 0 with these weights)


def _config(temp_bug_fix: bool) -> dict:
    cfg = copy.deepcopy(kornia_loftr.default_cfg)
    cfg["resnetfpn"] = {"initial_dim": 16, "block_dims": [16, 24, 32]}
    cfg["coarse"].update(d_model=32, d_ffn=32, nhead=4, layer_names=["self", "cross"] * 2, temp_bug_fix=temp_bug_fix)
    cfg["fine"].update(d_model=16, d_ffn=16, nhead=4)
    cfg["match_coarse"]["thr"] = 0.0
    return cfg


def _pair(rng) -> tuple[np.ndarray, np.ndarray]:
    """8-bit random image and a copy shifted by whole coarse cells plus 10 % noise (so mutual NNs exist)."""
    img0 = rng.random((1, 1, H, W))
    img1 = 0.9 * np.roll(img0, shift=(8, -16), axis=(2, 3)) + 0.1 * rng.random((1, 1, H, W))
    gray = lambda x: np.round(np.clip(x, 0, 1) * 255) / 255  # noqa: E731
    return gray(img0).astype(np.float32), gray(img1).astype(np.float32)


def _torch_model(cfg, seed: int):
    torch.manual_seed(seed)
    model = kornia_loftr.LoFTR(pretrained=None, config=cfg)
    from onepose_jax.bench.cases import randomize_norms

    randomize_norms(model, seed + 1)  # non-trivial norms, so identity BatchNorm / LayerNorm cannot hide a bug
    with torch.no_grad():
        # keep the fine stage well conditioned, as the fixtures do (parity README, "Generation choices")
        model.fine_preprocess.down_proj.weight.mul_(0.25)
        model.fine_preprocess.merge_feat.weight.mul_(0.25)
    return model.eval()


@pytest.mark.parametrize("temp_bug_fix", [True, False])
def test_kornia_loftr_parity(temp_bug_fix):
    cfg = _config(temp_bug_fix)
    tmodel = _torch_model(cfg, seed=7)
    img0, img1 = _pair(np.random.RandomState(3))

    seen = {}
    # hooks must return None (a returned value would replace the module's output)
    hooks = [
        tmodel.backbone.register_forward_hook(lambda m, i, o: seen.update(backbone=o)),
        tmodel.coarse_matching.register_forward_hook(lambda m, i, o: seen.update(data=i[2])),
    ]
    with torch.no_grad():
        tout = tmodel({"image0": torch.from_numpy(img0), "image1": torch.from_numpy(img1)})
    for h in hooks:
        h.remove()

    sd = {k: v.detach().numpy() for k, v in tmodel.state_dict().items()}
    ours = build_loaded(LoFTR, loftr_config_from_reference(cfg), sd)
    im0 = jnp.asarray(np.transpose(img0, (0, 2, 3, 1)))
    im1 = jnp.asarray(np.transpose(img1, (0, 2, 3, 1)))
    feats, out = nnx.jit(lambda m, a, b: (m.features(a, b), m(a, b)))(ours, im0, im1)

    coarse_ref, fine_ref = (np.transpose(t.numpy(), (0, 2, 3, 1)) for t in seen["backbone"])
    for mine, ref in ((np.concatenate([feats.coarse0, feats.coarse1]), coarse_ref),
                      (np.concatenate([feats.fine0, feats.fine1]), fine_ref)):
        assert mine.shape == ref.shape
        assert np.abs(mine - ref).max() <= 1e-4 * np.abs(ref).max()

    check_conf(out.conf_matrix, seen["data"]["conf_matrix"].numpy())

    k0_ref, k1_ref = tout["keypoints0"].numpy(), tout["keypoints1"].numpy()
    n = k0_ref.shape[0]
    assert n >= 10, "the shifted pair must give real matches"
    valid = np.asarray(out.valid[0])
    assert valid.sum() == n and valid[:n].all()
    np.testing.assert_array_equal(np.asarray(out.i_ids[0, :n]), seen["data"]["i_ids"].numpy())
    np.testing.assert_array_equal(np.asarray(out.j_ids[0, :n]), seen["data"]["j_ids"].numpy())
    np.testing.assert_array_equal(np.asarray(out.mkpts0_f[0, :n]), k0_ref)
    assert np.abs(np.asarray(out.mkpts1_f[0, :n]) - k1_ref).max() <= KPT_TOL_PX
    np.testing.assert_allclose(np.asarray(out.mconf[0, :n]), tout["confidence"].numpy(), atol=1e-5, rtol=5e-5)
