"""Data parallel over 4 forced CPU devices gives the one-device loss and params; distributed init.

Run as a script, this file does the 4-device computation in a fresh process (XLA_FLAGS must be
set before JAX starts) and prints its results as JSON.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from onepose_jax.train.parallel import maybe_initialize_distributed


def _script(workdir: str) -> dict:
    import dataclasses

    import jax
    import jax.numpy as jnp
    from flax import nnx
    from onepose_jax.train import parallel
    from onepose_jax.train.config import TINY_TRAIN, OptimConfig
    from onepose_jax.train.loop import Task, train
    from onepose_jax.train.optim import make_optimizer, make_schedule
    from onepose_jax.train.step import make_train_step, split_model

    jax.config.update("jax_default_matmul_precision", "highest")
    assert len(jax.devices()) == 4, jax.devices()

    class ConvNet(nnx.Module):
        def __init__(self, rngs):
            # no conv bias before BN (as in ResNet): its gradient is ~0 and Adam would amplify
            # the rounding noise of that zero into full-size steps
            self.conv = nnx.Conv(2, 4, (3, 3), use_bias=False, rngs=rngs)
            self.bn = nnx.BatchNorm(4, rngs=rngs)
            self.head = nnx.Linear(4, 1, rngs=rngs)

        def __call__(self, x):
            h = jax.nn.relu(self.bn(self.conv(x)))
            return self.head(h.mean(axis=(1, 2)))[:, 0]

    def loss_fn(model, batch, key):
        err = jnp.mean((model(batch["x"]) - batch["y"]) ** 2)
        return err, {"mse": err}

    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 8, 6, 6, 2)).astype(np.float32)  # [accum, B, H, W, C]
    y = x.mean(axis=(2, 3, 4)) * 3.0
    cfg = OptimConfig(lr=5e-2, clip_norm=0.5, milestones_steps=(2,), accum_steps=2)
    out = {}
    for name, devs in (("one", jax.devices()[:1]), ("four", jax.devices())):
        mesh = parallel.make_mesh(devs)
        model = ConvNet(nnx.Rngs(0))
        model.train()
        graphdef, params, rest = split_model(model)
        sched = make_schedule(cfg, steps_per_epoch=1, total_steps=3)
        opt = make_optimizer(cfg, sched)
        params, rest = parallel.replicate((params, rest), mesh)
        state = parallel.replicate(opt.init(params), mesh)
        step = make_train_step(graphdef, loss_fn, opt, sched, accum_steps=2, mesh=mesh)
        batch = parallel.put_batch({"x": x, "y": y}, parallel.batch_sharding(mesh), global_batch=8)
        shard_shapes = sorted({s.data.shape for s in batch["x"].addressable_shards})
        losses = []
        for s in range(3):
            params, rest, state, m = step(params, rest, state, batch, jax.random.key(0), jnp.int32(s))
            losses.append(float(m["loss"]))
        leaf = jax.tree.leaves(params)[0]
        out[name] = {
            "losses": losses,
            "leaves": [np.asarray(v).ravel().tolist() for v in jax.tree.leaves((params, rest))],
            "batch_devices": len(batch["x"].sharding.device_set),
            "shard_shapes": [list(t) for t in shard_shapes],
            "params_replicated": bool(leaf.sharding.is_fully_replicated) and len(leaf.sharding.device_set) == len(devs),
        }

    class Data:
        def __len__(self):
            return 32

        def load(self, idx, seeds):
            xs = np.stack([np.random.default_rng(i).normal(size=(6, 6, 2)) for i in idx]).astype(np.float32)
            return {"x": xs, "y": xs.mean(axis=(1, 2, 3)) * 3.0}

    for name, devs in (("loop_one", jax.devices()[:1]), ("loop_four", jax.devices())):
        tcfg = dataclasses.replace(TINY_TRAIN, batch_size=8, epochs=2, workdir=str(Path(workdir) / name))
        res = train(ConvNet(nnx.Rngs(1)), Task(loss_fn, Data()), tcfg, mesh=parallel.make_mesh(devs))
        out[name] = {"leaves": [np.asarray(v).ravel().tolist() for v in jax.tree.leaves((res.params, res.rest))]}
    try:
        parallel.local_batch_slice(6, parallel.make_mesh())
        out["indivisible_error"] = None
    except ValueError as err:
        out["indivisible_error"] = str(err)
    return out


@pytest.mark.slow
def test_four_devices_match_one(tmp_path):
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip(),
    }
    proc = subprocess.run(
        [sys.executable, __file__, str(tmp_path)], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    one, four = res["one"], res["four"]
    assert four["batch_devices"] == 4 and four["shard_shapes"] == [[2, 2, 6, 6, 2]]
    assert one["batch_devices"] == 1 and one["shard_shapes"] == [[2, 8, 6, 6, 2]]
    assert four["params_replicated"] and one["params_replicated"]
    # the same maths with cross-device reductions in another order: float32 rounding only
    np.testing.assert_allclose(four["losses"], one["losses"], rtol=1e-5)
    assert one["losses"][2] < one["losses"][0]
    for a, b in zip(one["leaves"], four["leaves"], strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    for a, b in zip(res["loop_one"]["leaves"], res["loop_four"]["leaves"], strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    assert "not divisible" in res["indivisible_error"]


def test_distributed_init_only_when_asked(monkeypatch):
    import jax

    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    assert maybe_initialize_distributed({}) is False
    assert calls == []
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    assert maybe_initialize_distributed(env) is True
    assert calls == [{"coordinator_address": "10.0.0.1:1234", "num_processes": 2, "process_id": 1}]
    assert maybe_initialize_distributed({"ONEPOSE_DISTRIBUTED": "auto"}) is True
    assert calls[-1] == {}
    assert maybe_initialize_distributed({"ONEPOSE_DISTRIBUTED": ""}) is False
    with pytest.raises(ValueError, match="JAX_PROCESS_ID"):
        maybe_initialize_distributed({"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2"})


if __name__ == "__main__":
    print(json.dumps(_script(sys.argv[1])))
