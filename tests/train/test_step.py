"""The train step, schedules and optimiser: reference semantics on tiny NNX models."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.train.config import LOFTR_OPTIM, ONEPOSE_PLUS_OPTIM, OptimConfig
from onepose_jax.train.optim import make_optimizer, make_schedule, milestones_in_steps
from onepose_jax.train.step import make_train_step, split_model


class MLP(nnx.Module):
    def __init__(self, rngs: nnx.Rngs, *, bn: bool = False):
        self.bn = nnx.BatchNorm(3, momentum=0.9, rngs=rngs) if bn else None
        self.l1 = nnx.Linear(3, 16, rngs=rngs)
        self.l2 = nnx.Linear(16, 1, rngs=rngs)

    def __call__(self, x):
        if self.bn is not None:
            x = self.bn(x)
        return self.l2(jnp.tanh(self.l1(x)))[:, 0]


def mse_loss(model, batch, key):
    err = jnp.mean((model(batch["x"]) - batch["y"]) ** 2)
    return err, {"mse": err}


def make_batch(rng, n, accum=1):
    x = rng.normal(size=(accum, n, 3)).astype(np.float32)
    y = (x @ np.array([1.0, -2.0, 0.5], np.float32) + 0.1).astype(np.float32)
    return {"x": x, "y": y}


def fresh(bn=False, cfg=None):
    model = MLP(nnx.Rngs(0), bn=bn)
    model.train()
    graphdef, params, rest = split_model(model)
    cfg = cfg or OptimConfig(lr=1e-2, clip_norm=None, milestones_steps=())
    sched = make_schedule(cfg, steps_per_epoch=1, total_steps=100)
    opt = make_optimizer(cfg, sched)
    return graphdef, params, rest, opt, sched


def test_loftr_warmup_then_multistep():
    spe = 625  # 1875 warm-up steps = 3 epochs in the reference config
    sched = make_schedule(LOFTR_OPTIM, steps_per_epoch=spe, total_steps=30 * spe)
    lr, w = LOFTR_OPTIM.lr, LOFTR_OPTIM.warmup_steps
    for t in (0, 1, 500, 1874):
        # LoFTR optimizer_step: base + t/W * |lr - base| with base = 0.1 lr
        assert float(sched(t)) == pytest.approx(0.1 * lr + t / w * 0.9 * lr, rel=1e-6)
    assert float(sched(w)) == pytest.approx(lr, rel=1e-6)
    assert float(sched(8 * spe - 1)) == pytest.approx(lr, rel=1e-6)
    assert float(sched(8 * spe)) == pytest.approx(lr / 2, rel=1e-6)
    assert float(sched(12 * spe)) == pytest.approx(lr / 4, rel=1e-6)
    assert float(sched(29 * spe)) == pytest.approx(lr / 32, rel=1e-6)


def test_multistep_matches_torch_per_epoch():
    torch = pytest.importorskip("torch")
    spe = 7
    sched = make_schedule(ONEPOSE_PLUS_OPTIM, steps_per_epoch=spe, total_steps=25 * spe)
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=ONEPOSE_PLUS_OPTIM.lr)
    ms = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[3, 6, 9, 12], gamma=0.5)
    for epoch in range(25):
        expected = opt.param_groups[0]["lr"]
        for i in range(spe):
            assert float(sched(epoch * spe + i)) == pytest.approx(expected, rel=1e-6), (epoch, i)
        opt.step()
        ms.step()
    assert milestones_in_steps(ONEPOSE_PLUS_OPTIM, spe) == (21, 42, 63, 84)


def test_cosine_after_warmup():
    cfg = OptimConfig(lr=1.0, schedule="cosine", warmup_steps=10, warmup_ratio=0.0, cosine_final_ratio=0.1)
    sched = make_schedule(cfg, steps_per_epoch=1, total_steps=110)
    assert float(sched(0)) == 0.0
    assert float(sched(10)) == pytest.approx(1.0)
    assert float(sched(60)) == pytest.approx(0.1 + 0.9 * 0.5, rel=1e-6)
    assert float(sched(110)) == pytest.approx(0.1, rel=1e-6)
    vals = [float(sched(t)) for t in range(10, 111)]
    assert all(a >= b for a, b in zip(vals, vals[1:], strict=False))


def test_adamw_and_clipping_match_torch():
    torch = pytest.importorskip("torch")
    cfg = OptimConfig(lr=3e-2, weight_decay=0.1, clip_norm=0.5, milestones_steps=(3,), gamma=0.5)
    sched = make_schedule(cfg, steps_per_epoch=1, total_steps=6)
    opt = make_optimizer(cfg, sched)
    rng = np.random.default_rng(1)
    w0 = rng.normal(size=(5,)).astype(np.float32)
    grads = [rng.normal(size=(5,)).astype(np.float32) * s for s in (0.1, 3.0, 1.0, 0.2, 5.0, 0.7)]
    params = {"w": jnp.asarray(w0)}
    state = opt.init(params)
    tp = torch.nn.Parameter(torch.tensor(w0))
    topt = torch.optim.AdamW([tp], lr=cfg.lr, weight_decay=0.1, betas=(0.9, 0.999), eps=1e-8)
    tsched = torch.optim.lr_scheduler.MultiStepLR(topt, milestones=[3], gamma=0.5)
    for g in grads:
        upd, state = opt.update({"w": jnp.asarray(g)}, state, params)
        params = jax.tree.map(lambda a, b: a + b, params, upd)
        tp.grad = torch.tensor(g)
        torch.nn.utils.clip_grad_norm_([tp], 0.5)
        topt.step()
        tsched.step()  # one "epoch" per step here
    np.testing.assert_allclose(np.asarray(params["w"]), tp.detach().numpy(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("unroll", [False, True])  # the rolled scan (accelerators) and unrolled (CPU default)
def test_accumulation_equals_one_big_batch(unroll):
    rng = np.random.default_rng(0)
    big = make_batch(rng, 8)
    micro = jax.tree.map(lambda a: a.reshape(2, 4, *a.shape[2:]), big)
    outs = []
    for k, batch in ((1, big), (2, micro)):
        graphdef, params, rest, opt, sched = fresh()
        step = make_train_step(graphdef, mse_loss, opt, sched, accum_steps=k, unroll=unroll)
        state = opt.init(params)
        for s in range(3):
            params, rest, state, metrics = step(params, rest, state, batch, jax.random.key(0), jnp.int32(s))
        outs.append((params, metrics))
    (p1, m1), (p2, m2) = outs
    assert float(m1["loss"]) == pytest.approx(float(m2["loss"]), rel=1e-5)
    assert float(m1["grad_norm"]) == pytest.approx(float(m2["grad_norm"]), rel=1e-5)
    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    first = fresh()[1]
    assert not np.allclose(np.asarray(jax.tree.leaves(first)[0]), np.asarray(jax.tree.leaves(p1)[0]))


@pytest.mark.parametrize("unroll", [False, True])
def test_batchstat_carried_through_micro_batches(unroll):
    rng = np.random.default_rng(2)
    batch = make_batch(rng, 6, accum=2)
    graphdef, params, rest, opt, sched = fresh(bn=True)
    step = make_train_step(graphdef, mse_loss, opt, sched, accum_steps=2, unroll=unroll)
    _, rest1, _, _ = step(params, rest, opt.init(params), batch, jax.random.key(0), jnp.int32(0))
    # flax BatchNorm: ra <- momentum * ra + (1 - momentum) * batch statistic, once per micro-batch
    mean, var = np.zeros(3), np.ones(3)
    for x in batch["x"]:
        mean = 0.9 * mean + 0.1 * x.mean(0)
        var = 0.9 * var + 0.1 * x.var(0)
    np.testing.assert_allclose(np.asarray(rest1["bn"]["mean"][...]), mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(rest1["bn"]["var"][...]), var, rtol=1e-5, atol=1e-6)


def test_eval_mode_leaves_batchstat_alone():
    model = MLP(nnx.Rngs(0), bn=True)
    model.eval()
    graphdef, params, rest = split_model(model)
    cfg = OptimConfig(lr=1e-2, clip_norm=None, milestones_steps=())
    sched = make_schedule(cfg, steps_per_epoch=1, total_steps=10)
    opt = make_optimizer(cfg, sched)
    before = jax.tree.map(np.asarray, rest)
    step = make_train_step(graphdef, mse_loss, opt, sched)
    _, rest1, _, _ = step(params, rest, opt.init(params), make_batch(np.random.default_rng(0), 4), jax.random.key(0), jnp.int32(0))
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(rest1), strict=True):
        np.testing.assert_array_equal(a, np.asarray(b))


def test_key_is_fold_in_of_step_and_micro_index():
    def noisy(model, batch, key):
        r = jax.random.normal(key, ())
        return jnp.mean(model(batch["x"])) * 0.0 + r, {"r": r}

    graphdef, params, rest, opt, sched = fresh()
    step = make_train_step(graphdef, noisy, opt, sched, donate=False)
    batch = make_batch(np.random.default_rng(0), 4)
    state = opt.init(params)
    key = jax.random.key(7)
    got5 = float(step(params, rest, state, batch, key, jnp.int32(5))[3]["r"])
    again = float(step(params, rest, state, batch, key, jnp.int32(5))[3]["r"])
    got6 = float(step(params, rest, state, batch, key, jnp.int32(6))[3]["r"])
    expected = float(jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, 5), 0), ()))
    assert got5 == expected == again
    assert got6 != got5


def test_donation_and_lr_metric():
    graphdef, params, rest, opt, sched = fresh(cfg=OptimConfig(lr=0.5, warmup_steps=4, milestones_steps=()))
    step = make_train_step(graphdef, mse_loss, opt, sched)
    state = opt.init(params)
    leaf = jax.tree.leaves(params)[0]
    new_params, _, _, metrics = step(params, rest, state, make_batch(np.random.default_rng(0), 4), jax.random.key(0), jnp.int32(2))
    assert leaf.is_deleted()
    assert not jax.tree.leaves(new_params)[0].is_deleted()
    assert float(metrics["lr"]) == pytest.approx(0.05 + 2 / 4 * 0.45)
    assert set(metrics) == {"loss", "mse", "grad_norm", "lr"}


def test_bad_loss_and_batch_are_named():
    graphdef, params, rest, opt, sched = fresh()
    state = opt.init(params)
    batch = make_batch(np.random.default_rng(0), 4)

    def vector_loss(model, b, key):
        return model(b["x"]), {}

    with pytest.raises(TypeError, match="scalar loss"):
        make_train_step(graphdef, vector_loss, opt, sched, donate=False)(params, rest, state, batch, jax.random.key(0), jnp.int32(0))
    with pytest.raises(ValueError, match="accum_steps=2"):
        make_train_step(graphdef, mse_loss, opt, sched, accum_steps=2, donate=False)(
            params, rest, state, batch, jax.random.key(0), jnp.int32(0)
        )


@pytest.mark.usefixtures("unchecked")  # our ValueError for a bad schedule, not the checker's Literal error
def test_config_validation():
    with pytest.raises(ValueError, match="accum_steps"):
        OptimConfig(accum_steps=0)
    with pytest.raises(ValueError, match="schedule"):
        dataclasses.replace(OptimConfig(), schedule="poly")
