"""convert: the naming rule on a mock NNX net (vs torch), error reports, full-size layouts, real models."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets.convert import (
    ConversionError,
    abstract_model,
    convert_state_dict,
    detect_model_kind,
    load_state_dict,
    strip_prefix,
    to_torch_state_dict,
    torch_layout,
)

# ------------------------------------------------------------------------------------------ mock network


class Act(nnx.Module):
    """Parameterless Sequential entry (a torch ReLU): keeps the list indices aligned with torch."""

    def __call__(self, x):
        return jax.nn.relu(x)


class MockNet(nnx.Module):
    """Follows the naming contract: Conv (non-square, with and without bias), BatchNorm, LayerNorm, Linear,
    `nnx.List` with parameterless gaps at torch indices 2 and 1."""

    def __init__(self, config=None, *, rngs: nnx.Rngs):
        self.stem = nnx.List([nnx.Conv(2, 4, (3, 2), use_bias=False, padding="VALID", rngs=rngs),
                              nnx.BatchNorm(4, use_running_average=True, rngs=rngs), Act(),
                              nnx.Conv(4, 3, (1, 1), padding="VALID", rngs=rngs)])
        self.head = nnx.List([nnx.Linear(3, 5, rngs=rngs), Act(), nnx.Linear(5, 6, rngs=rngs)])
        self.norm = nnx.LayerNorm(6, epsilon=1e-5, rngs=rngs)

    def __call__(self, x):
        """x [B, H, W, 2] -> [B, H-2, W-1, 6]."""
        for layer in self.stem:
            x = layer(x)
        for layer in self.head:
            x = layer(x)
        return self.norm(x)


MOCK_LAYOUT = {
    "stem.0.weight": (4, 2, 3, 2), "stem.1.weight": (4,), "stem.1.bias": (4,), "stem.1.running_mean": (4,),
    "stem.1.running_var": (4,), "stem.3.weight": (3, 4, 1, 1), "stem.3.bias": (3,), "head.0.weight": (5, 3),
    "head.0.bias": (5,), "head.2.weight": (6, 5), "head.2.bias": (6,), "norm.weight": (6,), "norm.bias": (6,),
}


def random_state_dict(layout, seed=0):
    rng = np.random.default_rng(seed)
    sd = {k: rng.standard_normal(s).astype(np.float32) for k, s in layout.items()}
    for k in list(sd):
        if k.endswith("running_var"):
            sd[k] = np.abs(sd[k]) + 0.5
        if k.endswith("running_mean"):
            sd[k[: -len("running_mean")] + "num_batches_tracked"] = np.array(17, np.int64)
    return sd


def torch_mock(torch):
    net = torch.nn.Module()
    net.stem = torch.nn.Sequential(torch.nn.Conv2d(2, 4, (3, 2), bias=False), torch.nn.BatchNorm2d(4),
                                   torch.nn.ReLU(), torch.nn.Conv2d(4, 3, 1))
    net.head = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.ReLU(), torch.nn.Linear(5, 6))
    net.norm = torch.nn.LayerNorm(6)
    return net.eval()


def test_layout_follows_the_rule():
    layout = torch_layout(abstract_model(MockNet, None))
    assert {k: s.torch_shape for k, s in layout.items()} == MOCK_LAYOUT


def test_mock_matches_torch_forward():
    torch = pytest.importorskip("torch")
    tnet = torch_mock(torch)
    with torch.no_grad():
        for p in tnet.parameters():
            p.copy_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
        tnet.stem[1].running_mean.copy_(torch.tensor([0.3, -0.2, 0.1, 0.5]))
        tnet.stem[1].running_var.copy_(torch.tensor([0.5, 1.5, 2.0, 0.7]))
    x = np.random.default_rng(1).standard_normal((2, 2, 7, 6)).astype(np.float32)
    with torch.no_grad():
        t = tnet.stem(torch.from_numpy(x)).permute(0, 2, 3, 1)
        want = tnet.norm(tnet.head(t)).numpy()
    model = nnx.eval_shape(lambda: MockNet(rngs=nnx.Rngs(0)))  # every array comes from the state dict
    report = load_state_dict(model, {k: v.numpy() for k, v in tnet.state_dict().items()})
    assert report.n_tensors == len(MOCK_LAYOUT) and report.dropped == ("stem.1.num_batches_tracked",)
    got = np.asarray(model(jnp.asarray(np.transpose(x, (0, 2, 3, 1)))))
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)


def test_values_land_transposed_and_round_trip():
    sd = random_state_dict(MOCK_LAYOUT)
    model = nnx.eval_shape(lambda: MockNet(rngs=nnx.Rngs(0)))
    load_state_dict(model, {"matcher." + k: v for k, v in sd.items()})
    np.testing.assert_array_equal(model.head[0].kernel[...], sd["head.0.weight"].T)
    np.testing.assert_array_equal(model.stem[0].kernel[...][2, 1, 0, 3], sd["stem.0.weight"][3, 0, 2, 1])
    np.testing.assert_array_equal(model.stem[1].var[...], sd["stem.1.running_var"])
    np.testing.assert_array_equal(model.norm.scale[...], sd["norm.weight"])
    back = to_torch_state_dict(model)
    assert set(back) == set(MOCK_LAYOUT)
    for k, v in back.items():
        np.testing.assert_array_equal(v, sd[k])


def test_every_problem_is_named_and_nothing_loads():
    sd = random_state_dict(MOCK_LAYOUT)
    del sd["stem.3.bias"], sd["norm.weight"]
    sd["head.1.weight"] = np.zeros((5, 5), np.float32)
    sd["head.0.num_batches_tracked"] = np.array(1)  # only dropped where a BatchNorm is
    sd["head.2.weight"] = np.zeros((5, 6), np.float32)  # transposed: an un-converted Flax kernel
    sd["stem.0.weight"] = np.zeros((4, 2, 2, 3), np.float32)  # kernel H and W swapped
    sd["head.0.bias"] = np.zeros(5, np.int64)
    model = MockNet(rngs=nnx.Rngs(0))
    before = jax.tree.map(np.array, nnx.state(model))
    with pytest.raises(ConversionError) as info:
        load_state_dict(model, sd)
    err = info.value
    assert set(err.missing) == {"stem.3.bias", "norm.weight"}
    assert set(err.unexpected) == {"head.1.weight", "head.0.num_batches_tracked"}
    assert err.mismatched["head.2.weight"][:2] == ((6, 5), (5, 6))
    assert err.mismatched["stem.0.weight"][:2] == ((4, 2, 3, 2), (4, 2, 2, 3))
    assert "int64" in err.mismatched["head.0.bias"][2]
    msg = str(err)
    assert "7 problem(s)" in msg and "head.2.weight: expected [6, 5], got [5, 6]" in msg
    assert isinstance(err, ValueError)
    after = jax.tree.map(np.array, nnx.state(model))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True))


def test_prefix_handling_and_dtype_cast():
    sd = {k: v.astype(np.float64) for k, v in random_state_dict(MOCK_LAYOUT).items()}
    with pytest.raises(ConversionError) as info:
        convert_state_dict(abstract_model(MockNet, None), {"matcher." + k: v for k, v in sd.items()}, strip=None)
    assert len(info.value.missing) == len(MOCK_LAYOUT)
    state, _ = convert_state_dict(abstract_model(MockNet, None), sd)
    assert state["head"][0]["kernel"].get_value().dtype == np.float32
    assert strip_prefix({"matcher.a": 1, "b": 2}, "matcher.") == {"a": 1, "b": 2}


# ------------------------------------------------------------------------------------------ full-size layouts

KINDS = {"OnePosePlus_model": "matcher", "LoFTR_outdoor": "loftr_outdoor", "LoFTR_for_OnePose_Plus": "loftr_sfm"}


def default_layouts(parity_dir):
    return json.loads((parity_dir / "keys_default.json").read_text())["models"]


@pytest.mark.parametrize("ref_name", sorted(KINDS))
def test_kind_detection_from_full_size_keys(parity_dir, ref_name):
    keys = default_layouts(parity_dir)[ref_name]["keys"]
    assert detect_model_kind(keys) == KINDS[ref_name]
    assert detect_model_kind(["matcher." + k for k in keys]) == KINDS[ref_name]


def test_kind_detection_rejects_other_networks():
    with pytest.raises(ValueError, match="cannot tell the model kind"):
        detect_model_kind(MOCK_LAYOUT)


def test_full_size_backbone_layout(parity_dir):
    from onepose_jax.nets.backbone import ResNetFPN
    from onepose_jax.nets.configs import LOFTR_OUTDOOR

    ref = default_layouts(parity_dir)["LoFTR_outdoor"]["keys"]
    ref = {k[len("backbone."):]: tuple(s) for k, s in ref.items()
           if k.startswith("backbone.") and not k.endswith("num_batches_tracked")}
    layout = torch_layout(abstract_model(ResNetFPN, LOFTR_OUTDOOR.backbone))
    assert {k: s.torch_shape for k, s in layout.items()} == ref


def _close(fx, name, got, transform=None):
    want = fx[name] if transform is None else transform(fx[name])
    got = np.asarray(got)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    dev = json.loads(str(fx["meta"]))["arrays"][name].get("fp64_dev", 0.0)
    tol = max(1e-5 * float(np.abs(want).max()), 10 * (dev if isinstance(dev, float | int) else 0.0))
    err = float(np.abs(got.astype(np.float64) - want).max())
    assert err <= tol, f"{name}: max|diff| {err:.3g} > {tol:.3g}"


def _nhwc(x):
    return np.transpose(x, (0, 2, 3, 1))


def test_backbone_fixture_stages(parity_dir):
    # The converted reduced-size weights reproduce the reference's backbone stages (conv transposes, BN
    # statistics, a strided BasicBlock with its downsample branch, a 1x1 FPN conv), from the recorded inputs.
    from onepose_jax.nets.backbone import ResNetFPN
    from onepose_jax.nets.configs import BackboneConfig

    z = np.load(parity_dir / "onepose_small_weights.npz")
    sd = {k[3:]: z[k] for k in z.files if k.startswith("sd/backbone.")}
    model = nnx.eval_shape(lambda: ResNetFPN(BackboneConfig(32, (32, 48, 64)), rngs=nnx.Rngs(0)))
    load_state_dict(model, strip_prefix(sd, "backbone."))
    fx = np.load(parity_dir / "onepose_small_backbone_internals.npz")
    x = model.conv1(jnp.asarray(_nhwc(fx["input/image"])))
    _close(fx, "backbone.conv1#0.0", x, _nhwc)
    _close(fx, "backbone.bn1#0.0", model.bn1(x, use_running_average=True), _nhwc)
    x2 = jnp.asarray(_nhwc(fx["backbone.layer2#0.0"]))
    x3 = x2
    for block in model.layer3:
        x3 = block(x3, use_running_average=True)
    _close(fx, "backbone.layer3#0.0", x3, _nhwc)
    _close(fx, "backbone.layer2_outconv#0.0", model.layer2_outconv(x2), _nhwc)


# ------------------------------------------------------------------------------------------ real networks


@pytest.mark.parametrize("ref_name", sorted(KINDS))
def test_full_size_layouts_convert(parity_dir, ref_name):
    # The released checkpoints' layout fits the reference-size presets exactly (abstract models: no init).
    from onepose_jax.nets.convert import model_class_and_preset

    ref = default_layouts(parity_dir)[ref_name]
    cls, preset = model_class_and_preset(KINDS[ref_name])
    model = abstract_model(cls, preset)
    layout = {k: s.torch_shape for k, s in torch_layout(model).items()}
    assert layout == {k: tuple(s) for k, s in ref["keys"].items() if not k.endswith("num_batches_tracked")}
    sd = {"matcher." + k: np.zeros(s, np.int64 if k in ref["non_float32"] else np.float32)
          for k, s in ref["keys"].items()}
    state, report = convert_state_dict(model, sd)
    assert report.n_tensors + len(report.dropped) == ref["n_keys"] and report.n_params == ref["n_params"]
    n_stats = sum(s[0] for k, s in ref["keys"].items() if k.endswith(("running_mean", "running_var")))
    assert report.n_values == ref["n_params"] + n_stats
    assert len(jax.tree.leaves(state)) == report.n_tensors
    # one shape off is reported with both shapes and nothing else
    first = next(k for k in ref["keys"] if k.endswith("q_proj.weight"))
    sd["matcher." + first] = np.zeros((*ref["keys"][first], 1), np.float32)
    with pytest.raises(ConversionError) as info:
        convert_state_dict(model, sd)
    assert list(info.value.mismatched) == [first] and not info.value.missing and not info.value.unexpected


def _fixture_model(parity_dir, name):
    from onepose_jax.nets import configs

    z = np.load(parity_dir / f"{name}_weights.npz")
    cfg = json.loads(str(z["meta"]))["config"]
    if name == "onepose_small":
        from onepose_jax.nets.matcher import OnePosePlusMatcher

        model = nnx.eval_shape(lambda: OnePosePlusMatcher(configs.matcher_config_from_reference(cfg), rngs=nnx.Rngs(0)))
    else:
        from onepose_jax.nets.loftr import LoFTR

        model = nnx.eval_shape(lambda: LoFTR(configs.loftr_config_from_reference(cfg), rngs=nnx.Rngs(0)))
    sd = {"matcher." + k[3:]: z[k] for k in z.files if k.startswith("sd/")}
    assert detect_model_kind(sd) == {"loftr_small": "loftr_outdoor", "sfmloftr_small": "loftr_sfm",
                                     "onepose_small": "matcher"}[name]
    load_state_dict(model, sd)
    return model


@pytest.mark.parametrize("name", ["loftr_small", "sfmloftr_small"])
def test_loftr_fixture_stages(parity_dir, name):
    # Converted reduced-size weights reproduce the reference's coarse and fine transformers (and LoFTR's
    # fine_preprocess projections): every Linear / LayerNorm key of the two stacks is on this path.
    from onepose_jax.nets.loftr import BackboneFeatures

    model = _fixture_model(parity_dir, name)
    bb = np.load(parity_dir / f"{name}_backbone.npz")
    co = np.load(parity_dir / f"{name}_coarse.npz")
    c, f = _nhwc(bb["backbone#0.0"]), _nhwc(bb["backbone#0.1"])
    feats = BackboneFeatures(c[:1], c[1:], f[:1], f[1:])
    # each stage jitted: one compile instead of one per operation
    stage = nnx.jit(lambda m, a, b: m.loftr_coarse(m.position_encoded(a), m.position_encoded(b)))(
        model, feats.coarse0, feats.coarse1)
    _close(co, "loftr_coarse#0.0", stage[0])
    _close(co, "loftr_coarse#0.1", stage[1])
    run = "thr0.2" if name == "loftr_small" else "refine"
    fine = np.load(parity_dir / (f"{name}_match.npz" if name == "loftr_small" else f"{name}_refine.npz"))
    win0, win1 = fine[f"{run}/fine_preprocess#0.0"], fine[f"{run}/fine_preprocess#0.1"]
    if name == "loftr_small":
        ids0, ids1 = fine[f"{run}/data/i_ids"][None], fine[f"{run}/data/j_ids"][None]
        w0, w1 = nnx.jit(lambda m, *a: m.fine_preprocess(a[0], a[1], a[2], a[3], c.shape[2], c.shape[2], a[4], a[5]))(
            model, f[:1], f[1:], ids0, ids1, co["loftr_coarse#0.0"], co["loftr_coarse#0.1"])
        _close(fine, f"{run}/fine_preprocess#0.0", w0[0])
        _close(fine, f"{run}/fine_preprocess#0.1", w1[0])
    out0, out1 = nnx.jit(lambda m, a, b: m.loftr_fine(a, b))(model, jnp.asarray(win0), jnp.asarray(win1))
    _close(fine, f"{run}/loftr_fine#0.0", out0)
    _close(fine, f"{run}/loftr_fine#0.1", out1)


def test_matcher_fixture_stages(parity_dir):
    model = _fixture_model(parity_dir, "onepose_small")
    bb = np.load(parity_dir / "onepose_small_backbone.npz")
    co = np.load(parity_dir / "onepose_small_coarse.npz")
    mt = np.load(parity_dir / "onepose_small_match.npz")
    enc = nnx.jit(lambda m, x: m.kpt_3d_pos_encoding(x))(model, jnp.asarray(co["aux/kpts3d_normalized"]))
    _close(co, "kpt_3d_pos_encoding.encoder.9#0.0", enc)
    desc3d = np.transpose(co["kpt_3d_pos_encoding#0.0"], (0, 2, 1))  # descriptors + xyz encoding, [B, N, Cc]
    stage = nnx.jit(lambda m, c, d: m.coarse(c, d))(model, _nhwc(bb["backbone#0.0"]), desc3d)
    _close(co, "loftr_coarse#0.0", stage[0])  # 3D stream
    _close(co, "loftr_coarse#0.1", stage[1])  # query stream
    win = mt["thr0.1/fine_preprocess#0.1"]
    tok = np.transpose(mt["thr0.1/fine_preprocess#0.0"], (0, 2, 1))
    out_win, out_tok = nnx.jit(lambda m, a, b: m.loftr_fine(a, b))(model, jnp.asarray(win), jnp.asarray(tok))
    _close(mt, "thr0.1/loftr_fine#0.1", out_win)
    _close(mt, "thr0.1/loftr_fine#0.0", out_tok)
