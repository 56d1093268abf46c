"""The loop: files it writes, validation cadence, data order, prefetching, config round trip."""

import dataclasses
import json
import threading
import time

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.ops.files import decode_config, encode_config
from onepose_jax.train.config import (
    LOFTR_OPTIM,
    ONEPOSE_PLUS_TRAIN,
    TINY_TRAIN,
    OptimConfig,
    TrainConfig,
    scaled_lr_and_warmup,
)
from onepose_jax.train.logging import truncate_jsonl
from onepose_jax.train.loop import Prefetcher, Task, epoch_permutation, step_indices, train


class Net(nnx.Module):
    def __init__(self, rngs):
        self.bn = nnx.BatchNorm(2, momentum=0.8, rngs=rngs)  # running stats settle within the run
        self.lin = nnx.Linear(2, 1, rngs=rngs)
        self.head = nnx.Linear(2, 1, rngs=rngs)

    def __call__(self, x):
        # a plain linear path (fast to fit) plus a BatchNorm branch (state to carry)
        return self.lin(x)[:, 0] + self.head(self.bn(x))[:, 0]


class Data:
    def __init__(self, n=40):
        rng = np.random.default_rng(0)
        self.x = rng.normal(size=(n, 2)).astype(np.float32) * 2 + 1
        self.y = self.x @ np.array([0.7, -1.3], np.float32)
        self.seen = []

    def __len__(self):
        return len(self.x)

    def load(self, indices, seeds):
        self.seen.append(indices.copy())
        return {"x": self.x[indices], "y": self.y[indices]}


def loss_fn(model, batch, key):
    err = jnp.mean((model(batch["x"]) - batch["y"]) ** 2)
    return err, {"mse": err}


def test_run_writes_metrics_validation_config_and_checkpoints(tmp_path):
    data = Data()
    calls = []

    def validate(model, step):
        calls.append((step, bool(model.bn.use_running_average)))
        return {"val_mse": float(jnp.mean((model(data.x) - data.y) ** 2))}

    cfg = dataclasses.replace(
        TINY_TRAIN,
        optim=OptimConfig(lr=2e-1, milestones_epochs=(3,), clip_norm=None),
        epochs=4,  # 10 steps per epoch
        workdir=str(tmp_path),
        log_every=2,
        ckpt_every=7,
        keep_last=2,
        val_every=5,
        best_metric="val_mse",
        progress=True,
    )
    res = train(Net(nnx.Rngs(0)), Task(loss_fn, data, validate), cfg, extra_config={"model": "Net"})
    assert res.step == 40 and res.start_step == 0
    assert calls == [(s, True) for s in range(5, 41, 5)]

    lines = [json.loads(t) for t in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    train_lines = [r for r in lines if "loss" in r]
    val_lines = [r for r in lines if "val/val_mse" in r]
    assert [r["step"] for r in train_lines] == list(range(2, 41, 2))
    assert [r["step"] for r in val_lines] == list(range(5, 41, 5))
    assert set(train_lines[0]) == {"step", "time", "samples_per_s", "loss", "mse", "lr", "grad_norm"}
    assert all(r["samples_per_s"] > 0 for r in train_lines)
    (first,) = [r for r in lines if "first_step_s" in r]
    assert first["step"] == 1 and first["first_step_s"] > 0
    assert train_lines[0]["lr"] == pytest.approx(0.2) and train_lines[-1]["lr"] == pytest.approx(0.1)
    assert val_lines[-1]["val/val_mse"] < 0.2 * val_lines[0]["val/val_mse"], val_lines

    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved == {"train": json.loads(json.dumps(encode_config(cfg))), "extra": {"model": "Net"}}
    assert decode_config(saved["train"]) == cfg
    steps = sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit())
    vals = {r["step"]: r["val/val_mse"] for r in val_lines}
    best = min(vals, key=vals.get)
    assert steps == sorted({35, 40, best})
    meta = json.loads((tmp_path / "checkpoints" / "40" / "meta" / "metadata").read_text())
    assert meta["step"] == 40 and meta["epoch"] == 4 and meta["index_in_epoch"] == 0 and meta["config"] == saved
    assert meta["samples_seen"] == 160

    # the data order: each epoch reads one permutation, in batches of 4
    seen = np.concatenate(data.seen)
    for e in range(4):
        np.testing.assert_array_equal(seen[e * 40 : (e + 1) * 40], epoch_permutation(cfg.seed, e, 40))


def test_step_indices_are_a_pure_function_of_seed_and_step():
    a, sa = step_indices(5, 7, 50, 8)
    b, sb = step_indices(5, 7, 50, 8)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(sa, sb)
    assert sa.shape == (8, 3) and (sa[:, 1] == 7).all()
    # 6 steps per epoch, step 7 is the 2nd batch of epoch 1
    np.testing.assert_array_equal(a, epoch_permutation(5, 1, 50)[8:16])
    assert not np.array_equal(epoch_permutation(5, 0, 50), epoch_permutation(5, 1, 50))
    epoch = np.concatenate([step_indices(5, s, 50, 8)[0] for s in range(6)])
    assert len(set(epoch.tolist())) == 48
    with pytest.raises(ValueError, match="smaller than one update"):
        step_indices(0, 0, 3, 4)


def test_prefetcher_order_is_independent_of_timing():
    rng = np.random.default_rng(0)
    delays = rng.uniform(0, 0.01, size=20)

    def produce(s):
        time.sleep(delays[s])
        return s * s

    got = list(Prefetcher(produce, range(3, 20), depth=3))
    assert got == [(s, s * s) for s in range(3, 20)]


def test_prefetcher_reraises_and_stops():
    def produce(s):
        if s == 4:
            raise OSError("image 4.png missing")
        return s

    pf = Prefetcher(produce, range(10), depth=2)
    with pytest.raises(RuntimeError, match="step 4: image 4.png missing"):
        list(pf)
    pf.close()

    pf = Prefetcher(lambda s: s, range(1000), depth=2)
    it = iter(pf)
    assert next(it) == (0, 0)
    pf.close()
    assert not any(t.name == "prefetch" and t is pf._thread and t.is_alive() for t in threading.enumerate())


def test_bad_data_source_is_named(tmp_path):
    class Short(Data):
        def load(self, indices, seeds):
            return {"x": self.x[indices][:-1], "y": self.y[indices]}

    cfg = dataclasses.replace(TINY_TRAIN, workdir=str(tmp_path))
    with pytest.raises(RuntimeError, match="expected leading axis 4"):
        train(Net(nnx.Rngs(0)), Task(loss_fn, Short()), cfg)
    with pytest.raises(ValueError, match="one update"):
        train(Net(nnx.Rngs(0)), Task(loss_fn, Data(3)), dataclasses.replace(cfg, workdir=str(tmp_path / "b")))


def test_config_round_trip_and_presets():
    for cfg in (TINY_TRAIN, ONEPOSE_PLUS_TRAIN, TrainConfig(optim=LOFTR_OPTIM, max_steps=9)):
        assert decode_config(json.loads(json.dumps(encode_config(cfg)))) == cfg
    assert ONEPOSE_PLUS_TRAIN.optim.accum_steps == 2 and ONEPOSE_PLUS_TRAIN.optim.clip_norm == 0.5
    # LoFTR at batch 16 instead of the canonical 64: lr / 4, warm-up steps x 4
    lr, warm = scaled_lr_and_warmup(LOFTR_OPTIM.lr, 64, 16, LOFTR_OPTIM.warmup_steps)
    assert lr == pytest.approx(2e-3) and warm == 7500


def test_truncate_jsonl_drops_steps_after_the_checkpoint(tmp_path):
    p = tmp_path / "m.jsonl"
    p.write_text('{"step": 1}\n{"step": 2}\n{"step": 3}\n{"step": 4, "lo')
    truncate_jsonl(p, max_step=2)
    assert p.read_text() == '{"step": 1}\n{"step": 2}\n'


def test_eval_mode_training_keeps_running_stats(tmp_path):
    cfg = dataclasses.replace(TINY_TRAIN, workdir=str(tmp_path), train_mode=False, epochs=1)
    model = Net(nnx.Rngs(0))
    before = np.asarray(model.bn.mean[...]).copy()
    kernel0 = np.asarray(model.lin.kernel[...]).copy()
    res = train(model, Task(loss_fn, Data()), cfg)
    np.testing.assert_array_equal(np.asarray(res.model.bn.mean[...]), before)
    assert not np.allclose(np.asarray(res.model.lin.kernel[...]), kernel0)
