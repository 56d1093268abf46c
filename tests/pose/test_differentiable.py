"""A pose loss back-propagated into the matcher (pose.differentiable, docs/differentiable.md): the gradient
reaches the fine stage and the backbone, not the parts the fine keypoints do not depend on, and one small
gradient step lowers the pose loss (a wrong sign, a dropped path or a garbage gradient does not)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

S = 128


@pytest.fixture(scope="module")
def query(tmp_path_factory):
    """A rendered object's ground-truth model and one test-sequence view with its GT 2D-3D correspondences."""
    from onepose_jax.data.onepose import read_object
    from onepose_jax.data.synth import PRESETS, load_bundled, render_capture
    from onepose_jax.data.views import RenderedViews
    from onepose_jax.nets.configs import LOFTR_SFM_TINY
    from onepose_jax.nets.loftr import LoFTR
    from onepose_jax.ops.geometry import points_visible
    from onepose_jax.sfm.gt_model import GroundTruthModelConfig, ground_truth_model
    from onepose_jax.train.supervision_3d import supervision_3d

    from ..nets._load import numpy_init

    spec = next(o.spec for o in load_bundled().objects if o.spec.name == "cereal")
    cfg = dataclasses.replace(PRESETS["tiny"], frames=6, test_frames=2, crop_size=S, full_size=(160, 128))
    cap = tmp_path_factory.mktemp("diff") / "0002-cereal-textured"
    render_capture(spec, cap, seed=4, config=cfg)
    views = RenderedViews(read_object(cap).sequence_dirs)
    model = ground_truth_model(views, numpy_init(LoFTR, LOFTR_SFM_TINY, 0),
                               GroundTruthModelConfig(ref_every=1, size=S, grid_stride=8, max_points=256))
    v = views.view(1, 0, S)
    _, seen = points_visible(model.points, v["T_cam_obj"], v["K"], v["depth"], rel_thr=0.03)
    sup = supervision_3d(jnp.asarray(model.points, jnp.float32), jnp.asarray(v["K"], jnp.float32),
                         jnp.asarray(v["T_cam_obj"], jnp.float32), (S, S), observed=jnp.asarray(seen))
    matched = np.flatnonzero(np.asarray(sup.matched))
    assert len(matched) >= 20
    k = 64
    i_ids = np.zeros(k, np.int32)
    i_ids[: min(k, len(matched))] = matched[:k]
    valid = np.arange(k) < len(matched)
    j_ids = np.asarray(sup.j_ids_gt)[i_ids].astype(np.int32)
    return {"image": jnp.asarray(v["image"], jnp.float32)[None, :, :, None],
            "points3d": jnp.asarray(model.points, jnp.float32)[None],
            "desc3d_fine": jnp.asarray(model.desc_fine, jnp.float32)[None],
            "i_ids": jnp.asarray(i_ids)[None], "j_ids": jnp.asarray(j_ids)[None], "valid": jnp.asarray(valid)[None],
            "K": jnp.asarray(v["K"], jnp.float32), "T": jnp.asarray(v["T_cam_obj"], jnp.float32)}


@pytest.mark.slow
def test_a_pose_loss_trains_the_matcher(query):
    from onepose_jax.nets.configs import MATCHER_TINY
    from onepose_jax.nets.matcher import OnePosePlusMatcher
    from onepose_jax.pose.differentiable import matcher_pose_loss

    from ..nets._load import numpy_init

    matcher = numpy_init(OnePosePlusMatcher, MATCHER_TINY, 0)
    matcher.eval()
    q = query

    def loss_fn(m):
        # the refinement starts at the true pose; the noisy fine keypoints of the untrained matcher move it away
        return matcher_pose_loss(m, q["image"], q["points3d"], q["desc3d_fine"], q["i_ids"], q["j_ids"], q["valid"],
                                 q["K"], q["T"], q["T"])

    value_and_grad = nnx.jit(nnx.value_and_grad(loss_fn))
    loss, grads = value_and_grad(matcher)
    g = nnx.state(grads, nnx.Param)
    g = jax.tree.map(np.asarray, g)  # the checks below in numpy: eager jnp would compile per leaf shape
    norms = {name: float(np.sqrt(sum(np.sum(np.square(x, dtype=np.float64)) for x in jax.tree.leaves(g[name]))))
             for name in ("backbone", "loftr_fine", "loftr_coarse", "kpt_3d_pos_encoding")}
    assert float(loss) > 0 and all(np.isfinite(v) for v in norms.values()), (loss, norms)
    assert norms["loftr_fine"] > 0 and norms["backbone"] > 0
    assert norms["loftr_coarse"] == 0 and norms["kpt_3d_pos_encoding"] == 0  # not on the fine keypoints' path
    # one gradient step predicted to lower the loss by 2 %: it does (first order), by about that much
    sq = float(sum(np.sum(np.square(x, dtype=np.float64)) for x in jax.tree.leaves(g)))
    lr = 0.02 * float(loss) / sq
    params = nnx.state(matcher, nnx.Param)
    nnx.update(matcher, jax.tree.map(lambda p, d: jnp.asarray(np.asarray(p) - np.float32(lr) * d), params, g))
    new = float(value_and_grad(matcher)[0])  # the compiled program again (a second one for the loss alone costs more)
    assert new < float(loss), (float(loss), new)
    assert 0.2 < (float(loss) - new) / (0.02 * float(loss)) < 5.0, (float(loss), new)
