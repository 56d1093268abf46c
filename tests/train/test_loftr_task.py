"""LoFTR training task: GT sampling, the loss falls on a fixed batch, `onepose train loftr` runs, resumes and
exports, and 4 forced CPU devices give the one-device loss and gradients.

Run as a script (`python test_loftr_task.py`, XLA_FLAGS forcing 4 host devices) this file computes the loss
and gradients of one batch on 1 and on 4 devices and prints them as JSON.
"""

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
from onepose_jax.nets.configs import LOFTR_SFM_TINY
from onepose_jax.nets.loftr import LoFTR
from onepose_jax.train.config import OptimConfig, TrainConfig
from onepose_jax.train.loftr_data import LoftrPairs, PairConfig
from onepose_jax.train.loftr_task import LoftrTaskConfig, make_loftr_loss, sample_gt_matches
from onepose_jax.train.loop import Task, train

SIZE = 64  # 8x8 coarse cells: tiny, but the GT, focal and fine paths are the real ones


def _pairs(n: int, seed: int = 0) -> dict:
    src = LoftrPairs((), PairConfig(size=SIZE, homography_prob=1.0, augment=None), seed=seed)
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



def test_loss_falls_on_a_fixed_batch(tmp_path):
    from ._fixed import FixedBatch  # here, not at the top: this file also runs as the 4-device script

    cfg = LoftrTaskConfig(size=SIZE, num_fine=16)
    batch = _pairs(2)
    tcfg = TrainConfig(optim=OptimConfig(lr=2e-3, schedule="constant", clip_norm=0.5), batch_size=2, max_steps=30,
                       workdir=str(tmp_path / "run"), log_every=1, ckpt_every=1000, progress=False, tensorboard=False,
                       async_checkpointing=False)
    model = LoFTR(LOFTR_SFM_TINY, rngs=nnx.Rngs(0))
    train(model, Task(make_loftr_loss(cfg), FixedBatch(batch)), tcfg)
    lines = [json.loads(s) for s in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    hist = [ln for ln in lines if "loss" in ln]
    assert [ln["step"] for ln in hist] == list(range(1, 31))
    first, last = hist[0], hist[-1]
    assert first["gt_per_pair"] > 10 and first["fine_per_pair"] == 16  # real supervision, all fine slots used
    assert last["loss"] < 0.7 * first["loss"], (first, last)
    assert last["loss_c"] < first["loss_c"] and last["loss_f"] < first["loss_f"]


def _cli(workdir, *extra):
    from onepose_jax.cli.train import run

    return run(["loftr", "--workdir", str(workdir), "--task.size", str(SIZE), "--task.num-fine", "8",
                "--task.length", "16", "--task.val-homography", "2", "--max-steps", "4", "--ckpt-every", "2",
                "--val-every", "4", "--log-every", "1", "--batch-size", "2", "--no-tensorboard",
                "--no-async-checkpointing", *extra])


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


def _value_and_grads(graphdef, loss_fn):
    @jax.jit
    def value_and_grads(params, rest, batch):
        def f(p):
            return loss_fn(nnx.merge(graphdef, p, rest, copy=True), batch, jax.random.key(7))

        return jax.value_and_grad(f, has_aux=True)(params)

    return value_and_grads


def _four_device_script() -> dict:
    from onepose_jax.train import parallel
    from onepose_jax.train.step import split_model

    jax.config.update("jax_default_matmul_precision", "highest")
    assert len(jax.devices()) == 4, jax.devices()
    cfg = LoftrTaskConfig(size=SIZE, num_fine=8)
    loss_fn = make_loftr_loss(cfg)
    host = _pairs(4, seed=1)
    out = {}
    for name, devs in (("one", jax.devices()[:1]), ("four", jax.devices())):
        mesh = parallel.make_mesh(devs)
        model = LoFTR(LOFTR_SFM_TINY, rngs=nnx.Rngs(0))
        model.train()
        graphdef, params, rest = split_model(model)
        params, rest = parallel.replicate((params, rest), mesh)
        batch = parallel.put_batch(host, parallel.batch_sharding(mesh, batch_axis=0), global_batch=4, batch_axis=0)

        (loss, terms), grads = _value_and_grads(graphdef, loss_fn)(params, rest, batch)
        out[name] = {"loss": float(loss), "terms": {k: float(v) for k, v in terms.items()},
                     "grads": [np.asarray(g).ravel().tolist() for g in jax.tree.leaves(grads)],
                     "batch_devices": len(jax.tree.leaves(batch)[0].sharding.device_set)}
    return out


@pytest.mark.slow
def test_four_devices_match_one_device():
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()}
    proc = subprocess.run([sys.executable, __file__], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    one, four = res["one"], res["four"]
    assert one["batch_devices"] == 1 and four["batch_devices"] == 4
    assert one["terms"]["gt_per_pair"] > 10
    np.testing.assert_allclose(four["loss"], one["loss"], rtol=1e-5)
    for k in one["terms"]:
        np.testing.assert_allclose(four["terms"][k], one["terms"][k], rtol=1e-5, err_msg=k)
    for a, b in zip(one["grads"], four["grads"], strict=True):
        a, b = np.asarray(a), np.asarray(b)
        # cross-device reductions in another order: float32 rounding relative to the leaf's scale
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5 * max(np.abs(a).max(), 1e-12))


if __name__ == "__main__":
    print(json.dumps(_four_device_script()))

