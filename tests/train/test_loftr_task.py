"""LoFTR training task: GT sampling, the loss falls on a fixed batch, `onepose train loftr` runs, resumes and
exports, and 4 forced CPU devices give the one-device loss and gradients.

Run as a script (`python test_loftr_task.py GRADS.npz`, XLA_FLAGS forcing 4 host devices) this file computes the
loss and gradients of one batch on 1 and on 4 devices, prints the losses as JSON and saves the gradients.
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.data.view_pairs import PairConfig
from onepose_jax.nets.configs import LOFTR_SFM_TINY
from onepose_jax.nets.loftr import LoFTR
from onepose_jax.train.config import OptimConfig, TrainConfig
from onepose_jax.train.loftr_data import LoftrPairs
from onepose_jax.train.loftr_task import LoftrTaskConfig, make_loftr_loss, sample_gt_matches
from onepose_jax.train.loop import Task, train

SIZE = 64  # 8x8 coarse cells: tiny, but the GT, focal and fine paths are the real ones
# the loss-falls test's task and optimiser; the CLI test passes the same (one step program for both)
LOSS_TASK = LoftrTaskConfig(size=SIZE, num_fine=16)
LOSS_OPTIM = OptimConfig(lr=2e-3, schedule="constant", clip_norm=0.5)


def _pairs(n: int, seed: int = 0) -> dict:
    src = LoftrPairs((), PairConfig(size=SIZE, homography_prob=1.0), seed=seed, augment=None)
    return src.load(np.arange(n), np.zeros((n, 3), np.int64))


def test_sample_gt_matches_draws_distinct_gt_cells():
    matched = np.zeros((2, 20), bool)
    matched[0, [1, 4, 7, 9, 15]] = True
    matched[1, :] = True
    i_ids, valid = sample_gt_matches(jax.random.key(3), jnp.asarray(matched), 8)
    i_ids, valid = np.asarray(i_ids), np.asarray(valid)
    assert i_ids.shape == valid.shape == (2, 8) and i_ids.dtype == np.int32
    assert valid[0].sum() == 5 and valid[1].all()
    assert set(i_ids[0][valid[0]]) == {1, 4, 7, 9, 15}
    assert len(set(i_ids[1])) == 8  # without replacement
    again, _ = sample_gt_matches(jax.random.key(4), jnp.asarray(matched), 8)
    assert not np.array_equal(np.asarray(again)[1], i_ids[1])  # the key decides the draw
    with pytest.raises(ValueError, match="exceeds"):
        sample_gt_matches(jax.random.key(0), jnp.asarray(matched), 21)



@pytest.mark.slow
def test_loss_falls_on_a_fixed_batch(tmp_path):
    from ._fixed import FixedBatch  # here, not at the top: this file also runs as the 4-device script

    cfg = LOSS_TASK
    batch = _pairs(2)
    tcfg = TrainConfig(optim=LOSS_OPTIM, batch_size=2, max_steps=30,
                       workdir=str(tmp_path / "run"), log_every=1, ckpt_every=1000, progress=False, tensorboard=False,
                       async_checkpointing=False)
    model = LoFTR(LOFTR_SFM_TINY, rngs=nnx.Rngs(0))
    train(model, Task(make_loftr_loss(cfg), FixedBatch(batch)), tcfg)
    lines = [json.loads(s) for s in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    hist = [ln for ln in lines if "loss" in ln]
    assert [ln["step"] for ln in hist] == list(range(1, 31))
    assert hist[0]["gt_per_pair"] > 10 and hist[0]["fine_per_pair"] == 16  # real supervision, all fine slots used
    # Robust statistics of the curve, not one step of one trajectory (the loss is noisy from step to step, and
    # float32 rounding differs between instruction sets): the median of the first 3 steps against the median
    # of the last 10. The fine loss falls fastest on an overfitted batch (0.4 -> 0.05 here); the coarse loss
    # starts near the focal clamp (0.25 x -log 1e-6 = 3.45) and leaves it slowly, by ~0.3 in 30 steps. Each
    # bound fails for a broken update (zero or wrong-sign gradients, an lr that never reaches the step, a loss
    # term dropped from the gradient): those leave a curve flat or rising.
    def fell(key):
        first = float(np.median([h[key] for h in hist[:3]]))
        last = float(np.median([h[key] for h in hist[-10:]]))
        return first, last

    (f0, f1), (c0, c1), (l0, l1) = fell("loss_f"), fell("loss_c"), fell("loss")
    assert f1 < 0.5 * f0, (f0, f1)
    assert c1 < c0 - 0.1, (c0, c1)
    assert l1 < 0.9 * l0, (l0, l1)


def _cli(workdir, *extra):
    from onepose_jax.cli.train import run

    from ._fixed import optimiser_flags

    # the task and optimiser of test_loss_falls_on_a_fixed_batch: the same step program, read from the persistent
    # compilation cache (tests/conftest.py) instead of compiled again
    return run(["loftr", "--workdir", str(workdir), "--task.size", str(LOSS_TASK.size), "--task.num-fine",
                str(LOSS_TASK.num_fine), *optimiser_flags(LOSS_OPTIM, batch_size=2), "--task.length", "16",
                "--task.val-homography", "2", "--max-steps", "4", "--ckpt-every", "2", "--val-every", "4",
                "--log-every", "1", "--no-tensorboard", "--no-async-checkpointing", *extra])


@pytest.mark.slow
def test_cli_trains_resumes_and_exports(tmp_path):
    from onepose_jax.cli.train import run
    from onepose_jax.nets.checkpoint import load_model

    work = tmp_path / "run"
    assert _cli(work) == 0
    first = [json.loads(s) for s in (work / "metrics.jsonl").read_text().splitlines()]
    assert sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit())[-1] == 4
    # lose the last checkpoint: the same command must restart from step 2 and redo steps 3 and 4 exactly
    shutil.rmtree(work / "checkpoints" / "4")
    assert _cli(work) == 0
    second = [json.loads(s) for s in (work / "metrics.jsonl").read_text().splitlines()]
    starts = [ln["step"] for ln in second if "first_step_s" in ln]
    assert starts == [1, 3]

    def losses(lines):
        return {ln["step"]: ln["loss"] for ln in lines if "loss" in ln}

    assert losses(second) == losses(first)  # bit-identical on CPU (same program, restored float32 state)
    assert any("val/homography_precision" in ln for ln in second)
    # a different configuration in the same workdir is refused
    with pytest.raises(ValueError, match="different config"):
        _cli(work, "--task.num-fine", "4")

    out = tmp_path / "exported"
    assert run(["export", "--workdir", str(work), "--out", str(out), "--step", "last"]) == 0
    model, config = load_model(out)
    assert config == LOFTR_SFM_TINY
    assert isinstance(model, LoFTR)


# ----------------------------------------------------------------------------------------- 4 devices

# The 1- and 4-device runs are compared in float64. Their programs differ only in the order of reductions (the
# cross-device all-reduce of loss and gradients, BatchNorm batch statistics over the sharded batch, XLA's
# tiling of per-device shapes): reassociated sums, whose rounding is the unit roundoff u times the magnitudes
# of the terms, propagated through the network. In float32 that reached 1.1e-5 of a leaf's largest gradient
# here and 1.3e-5 on an AVX2-only CPU (~200 u32, u32 = 6e-8): instruction-set dependent, and too close to a
# small bug for any fixed float32 tolerance. In float64 the same mechanism scales by u64 / u32 = 2^-29, to
# ~2e-14 (measured: 2.5e-14 to 2.8e-14). The tolerance sqrt(eps64) = 1.5e-8 of the leaf's (or the loss's)
# magnitude leaves a 5e5-fold margin above that whatever the instruction set, and sits 1e5-fold below what a
# sharding bug does (a missing all-reduce, per-device BatchNorm statistics, a mean over the local instead of
# the global batch, a shard loaded twice: relative errors of 1e-3 to 1; the test checks the last one).
FOUR_DEVICE_RTOL = float(np.sqrt(np.finfo(np.float64).eps))
# The network of the comparison: the tiny SfM LoFTR with one self and one cross coarse layer instead of two of
# each. Every part that sharding can break is still there (BatchNorm batch statistics in the backbone, the
# coarse transformer's both streams, the dual softmax and focal loss over the sharded batch, the fine stage's
# gathered windows); the repeated layers only lengthen the float64 compiles of both programs.
FOUR_DEVICE_NET = dataclasses.replace(LOFTR_SFM_TINY, coarse=dataclasses.replace(
    LOFTR_SFM_TINY.coarse, layer_names=("self", "cross")))


def _value_and_grads(graphdef, loss_fn):
    @jax.jit
    def value_and_grads(params, rest, batch):
        def f(p):
            return loss_fn(nnx.merge(graphdef, p, rest, copy=True), batch, jax.random.key(7))

        return jax.value_and_grad(f, has_aux=True)(params)

    return value_and_grads


def _as_float64(tree):
    return jax.tree.map(lambda a: np.asarray(a, np.float64) if np.issubdtype(np.asarray(a).dtype, np.floating)
                        else np.asarray(a), tree)


def _four_device_script(grads_path: str) -> dict:
    """The three runs' loss, terms, dtypes and batch devices; their gradients go to `grads_path` (npz: 3 x 1M
    float64 values, which as JSON text took seconds to print and parse)."""
    from onepose_jax.train import parallel
    from onepose_jax.train.step import split_model

    from tests.nets._load import numpy_init  # seeded numpy weights: no per-shape init programs to compile

    jax.config.update("jax_enable_x64", True)
    assert len(jax.devices()) == 4, jax.devices()
    cfg = LoftrTaskConfig(size=SIZE, num_fine=8)
    loss_fn = make_loftr_loss(cfg)
    host = _as_float64(_pairs(4, seed=1))
    # the same shard loaded twice (what a wrong batch slice does): must be far outside the tolerance
    dup = jax.tree.map(lambda a: np.concatenate([a[:3], a[:1]]), host)
    model = numpy_init(LoFTR, FOUR_DEVICE_NET)
    model.train()
    graphdef, params, rest = split_model(model)
    params, rest = _as_float64(params), _as_float64(rest)
    value_and_grads = _value_and_grads(graphdef, loss_fn)  # one jit: "four_dup" reuses the 4-device program
    out = {}
    for name, devs, data in (("one", jax.devices()[:1], host), ("four", jax.devices(), host),
                             ("four_dup", jax.devices(), dup)):
        mesh = parallel.make_mesh(devs)
        p, r = parallel.replicate((params, rest), mesh)
        batch = parallel.put_batch(data, parallel.batch_sharding(mesh, batch_axis=0), global_batch=4, batch_axis=0)
        (loss, terms), grads = value_and_grads(p, r, batch)
        leaves = jax.tree.leaves(grads)
        out[name] = {"loss": float(loss), "terms": {k: float(v) for k, v in terms.items()},
                     "grads": [np.asarray(g).ravel() for g in leaves],
                     "dtypes": sorted({str(g.dtype) for g in leaves} | {str(loss.dtype)}),
                     "batch_devices": len(jax.tree.leaves(batch)[0].sharding.device_set)}
    np.savez(grads_path, **{f"{name}/{i}": g for name, o in out.items() for i, g in enumerate(o.pop("grads"))})
    return out


def _worst_excess(ref: dict, other: dict) -> tuple[float, str]:
    """Largest max|other - ref| / (FOUR_DEVICE_RTOL x magnitude) over the loss, each term and each gradient
    leaf (magnitude: |loss|, |term|, the leaf's max |gradient|), and what it was."""
    rows = [("loss", abs(other["loss"] - ref["loss"]), abs(ref["loss"]))]
    rows += [(k, abs(other["terms"][k] - ref["terms"][k]), abs(ref["terms"][k])) for k in ref["terms"]]
    for i, (a, b) in enumerate(zip(ref["grads"], other["grads"], strict=True)):
        a, b = np.asarray(a), np.asarray(b)
        rows.append((f"grad leaf {i}", float(np.abs(b - a).max()), float(np.abs(a).max())))
    label, diff, scale = max(rows, key=lambda r: r[1] / (FOUR_DEVICE_RTOL * max(r[2], 1e-300)))
    return diff / (FOUR_DEVICE_RTOL * max(scale, 1e-300)), f"{label}: max|diff| {diff:.3g}, magnitude {scale:.3g}"


@pytest.mark.slow
def test_four_devices_match_one_device(tmp_path):
    """4 forced CPU devices give the 1-device loss, terms and gradients, in float64 to sqrt(eps64) relative (see
    FOUR_DEVICE_RTOL: float64 keeps reduction-order rounding 5e5-fold below it on any instruction set); the
    same program fed a batch with one shard duplicated is rejected by a factor of 1e8."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()}
    grads = tmp_path / "grads.npz"
    proc = subprocess.run([sys.executable, __file__, str(grads)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    with np.load(grads) as z:
        for name, run in res.items():
            run["grads"] = [z[f"{name}/{i}"] for i in range(sum(k.startswith(f"{name}/") for k in z.files))]
    one, four, dup = res["one"], res["four"], res["four_dup"]
    assert one["batch_devices"] == 1 and four["batch_devices"] == 4
    assert one["dtypes"] == four["dtypes"] == ["float64"], (one["dtypes"], four["dtypes"])
    assert one["terms"]["gt_per_pair"] > 10 and one["terms"]["fine_per_pair"] > 0
    excess, where = _worst_excess(one, four)
    print(f"\n4 vs 1 device (float64): worst {excess:.3g} x tolerance ({where})")
    assert excess <= 1.0, where
    excess, where = _worst_excess(one, dup)
    print(f"4 devices, one shard loaded twice: worst {excess:.3g} x tolerance ({where})")
    assert excess > 1e3, f"a duplicated shard is not detected: {where}"


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # for tests.*
    print(json.dumps(_four_device_script(sys.argv[1])))
