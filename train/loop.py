"""The one training loop: deterministic data order, prefetching, logging, validation, resume.

A network plugs in through a `Task`: its loss function (see `train.step`), its `DataSource`
and an optional validation callback. Data order is a pure function of (seed, step): update s
of epoch e = s // steps_per_epoch reads rows [pos*S, (pos+1)*S) of permutation(seed, e), with
S = batch_size * accum_steps, so a resumed run needs only the step to continue identically.
"""

from __future__ import annotations

import dataclasses
import json
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh
from onepose_jax.ops.files import atomic_write_text, encode_config
from onepose_jax.train import parallel
from onepose_jax.train.checkpoint import Checkpointer
from onepose_jax.train.config import TrainConfig
from onepose_jax.train.logging import RunLogger
from onepose_jax.train.optim import make_optimizer, make_schedule
from onepose_jax.train.step import LossFn, make_train_step, merge_model, split_model

# fields that change how a run is shown, not what it computes: may differ on resume
# (workdir: a run folder may be moved or copied and resumed from its new place)
_COSMETIC = ("progress", "tensorboard", "async_checkpointing", "prefetch", "log_every", "workdir")


@runtime_checkable  # Task.data is annotated with it, and the test run checks annotations (isinstance)
class DataSource(Protocol):
    """Random-access training examples.

    __len__: number of examples N.
    load(indices, seeds): examples `indices` ([n] int64) stacked into a pytree of numpy arrays
      with leading axis n. seeds: [n, 3] int64; `np.random.default_rng(seeds[i])` is example i's
      generator for augmentation (a pure function of run seed, step and position in the batch,
      so the result does not depend on threads, hosts or devices).
    """

    def __len__(self) -> int: ...

    def load(self, indices: np.ndarray, seeds: np.ndarray) -> Any: ...


@dataclasses.dataclass(frozen=True)
class Task:
    """The network-specific part of a training run.

    loss_fn(model, batch, key) -> (scalar loss, {term: scalar}) on one micro-batch.
    data: the DataSource of training examples.
    validate(model, step) -> {metric: float}: called every cfg.val_every steps with the model
      in eval mode; None = no validation.
    """

    loss_fn: LossFn
    data: DataSource
    validate: Callable[[nnx.Module, int], dict[str, float]] | None = None


@dataclasses.dataclass
class TrainResult:
    """Outcome of `train`: the model (eval mode), its state, and the steps run."""

    model: nnx.Module
    params: nnx.State
    rest: nnx.State
    step: int
    start_step: int
    last_metrics: dict[str, float]


class TrainingInterrupted(KeyboardInterrupt):
    """Raised by `train` on Ctrl-C (KeyboardInterrupt) after pending checkpoint writes have finished: `step`
    is the last update completed, `checkpoint` the newest complete checkpoint (None if none yet), from which
    the same call resumes."""

    def __init__(self, step: int, checkpoint: int | None, workdir: Path) -> None:
        where = f"checkpoint {checkpoint}" if checkpoint is not None else "the start (no checkpoint yet)"
        super().__init__(f"interrupted after step {step}; {workdir} resumes from {where}")
        self.step, self.checkpoint, self.workdir = step, checkpoint, workdir


def epoch_permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    """Order of the N examples in `epoch`: a pure function of (seed, epoch)."""
    return np.random.default_rng([seed, epoch]).permutation(n)


def step_indices(seed: int, step: int, n: int, samples_per_step: int) -> tuple[np.ndarray, np.ndarray]:
    """Example indices [S] and augmentation seeds [S, 3] of update `step` (drop-last epochs)."""
    steps_per_epoch = n // samples_per_step
    if steps_per_epoch < 1:
        raise ValueError(f"dataset of {n} examples is smaller than one update ({samples_per_step} samples)")
    epoch, pos = divmod(step, steps_per_epoch)
    idx = epoch_permutation(seed, epoch, n)[pos * samples_per_step : (pos + 1) * samples_per_step]
    seeds = np.stack(
        [np.full(samples_per_step, seed), np.full(samples_per_step, step), np.arange(samples_per_step)], axis=1
    ).astype(np.int64)
    return idx.astype(np.int64), seeds


class Prefetcher:
    """Background thread producing host batches for steps in order, `depth` ahead.

    produce(step) must be a pure function of step, so the output is the same whatever the
    thread timing. Exceptions in the thread are re-raised by the consuming iterator.
    """

    def __init__(self, produce: Callable[[int], Any], steps: range, depth: int) -> None:
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._steps = steps
        self._thread = threading.Thread(target=self._run, args=(produce,), daemon=True, name="prefetch")
        self._thread.start()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, produce: Callable[[int], Any]) -> None:
        for s in self._steps:
            try:
                item = (s, produce(s), None)
            except BaseException as err:  # handed to the consumer, which re-raises
                self._put((s, None, err))
                return
            if not self._put(item):
                return

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        for expected in self._steps:
            # a timed wait, so that the main thread returns to Python between waits: a Ctrl-C that the kernel
            # delivered to another thread (XLA's, orbax's, this one) is handled while waiting for data
            while True:
                try:
                    s, batch, err = self._q.get(timeout=0.1)
                    break
                except queue.Empty:
                    continue
            if err is not None:
                raise RuntimeError(f"data loading failed for step {s}: {err}") from err
            assert s == expected, (s, expected)
            yield s, batch

    def close(self) -> None:
        """Stop the thread (drops batches not yet consumed)."""
        self._stop.set()
        self._thread.join(timeout=10)


def _host_batch(data: DataSource, cfg: TrainConfig, step: int, rows: slice) -> Any:
    """This process's rows of update `step`, leaves [accum, B_local, ...]."""
    k, b = cfg.optim.accum_steps, cfg.batch_size
    idx, seeds = step_indices(cfg.seed, step, len(data), k * b)
    idx = idx.reshape(k, b)[:, rows].reshape(-1)
    seeds = seeds.reshape(k, b, 3)[:, rows].reshape(-1, 3)
    out = data.load(idx, seeds)
    n_local = rows.stop - rows.start

    def shape(x):
        x = np.asarray(x)
        if x.ndim == 0 or x.shape[0] != k * n_local:
            raise ValueError(f"DataSource.load returned a leaf of shape {x.shape}; expected leading axis {k * n_local}")
        return x.reshape(k, n_local, *x.shape[1:])

    return jax.tree.map(shape, out)


def _without_cosmetic(full_cfg: dict[str, Any]) -> dict[str, Any]:
    train = full_cfg.get("train", {})
    fields = {k: v for k, v in train.get("fields", {}).items() if k not in _COSMETIC}
    return {**full_cfg, "train": {**train, "fields": fields}}


def _check_config(workdir: Path, full_cfg: dict[str, Any], resuming: bool) -> None:
    """Write config.json; when resuming, first check that it holds the same (non-cosmetic) config.

    A folder without checkpoints has nothing to resume, so a config.json left by a start that failed
    before its first checkpoint is overwritten: the corrected command runs.
    """
    path = workdir / "config.json"
    if resuming and path.exists():
        try:
            stored = json.loads(path.read_text())
        except ValueError as err:
            raise ValueError(f"{path} is not valid JSON ({err}); restore it or use a new workdir") from err
        if _without_cosmetic(stored) != _without_cosmetic(full_cfg):
            raise ValueError(
                f"{path} holds a different config than this run; resume with the same config or use a new workdir"
            )
    atomic_write_text(path, json.dumps(full_cfg, indent=2, sort_keys=True) + "\n")


def train(
    model: nnx.Module,
    task: Task,
    cfg: TrainConfig,
    *,
    mesh: Mesh | None = None,
    extra_config: dict[str, Any] | None = None,
) -> TrainResult:
    """Train `model` on `task` under `cfg`, resuming from `cfg.workdir` if it has checkpoints.

    model: freshly initialised (its values are replaced by the checkpoint on resume).
    mesh: data-parallel mesh (default: all devices). extra_config: JSON-able description of the
    network/task (e.g. the model preset) saved with the train config beside the checkpoints.
    """
    mesh = parallel.make_mesh() if mesh is None else mesh
    workdir = Path(cfg.workdir)
    # one config codec (ops.files): `decode_config(config.json["train"])` gives the TrainConfig back
    full_cfg = json.loads(json.dumps({"train": encode_config(cfg), "extra": extra_config or {}}))
    is_main = jax.process_index() == 0

    samples_per_step = cfg.batch_size * cfg.optim.accum_steps
    steps_per_epoch = len(task.data) // samples_per_step
    if steps_per_epoch < 1:
        raise ValueError(f"{len(task.data)} examples < one update of {samples_per_step}; lower batch_size/accum")
    total = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * steps_per_epoch
    rows = parallel.local_batch_slice(cfg.batch_size, mesh)

    model.train() if cfg.train_mode else model.eval()
    graphdef, params, rest = split_model(model)
    schedule = make_schedule(cfg.optim, steps_per_epoch=steps_per_epoch, total_steps=total)
    optimizer = make_optimizer(cfg.optim, schedule)
    params, rest = parallel.replicate((params, rest), mesh)
    opt_state = parallel.replicate(optimizer.init(params), mesh)
    key_data = parallel.replicate(jax.random.key_data(jax.random.key(cfg.seed)), mesh)

    ckpt = Checkpointer(
        workdir / "checkpoints",
        keep_last=cfg.keep_last,
        best_metric=cfg.best_metric,
        best_mode=cfg.best_mode,
        asynchronous=cfg.async_checkpointing,
    )
    def belongs(step: int, meta: dict[str, Any]) -> None:
        if int(meta.get("step", -1)) != step:
            raise ValueError(f"checkpoint {step} in {workdir} records step {meta.get('step')}")
        if _without_cosmetic(meta.get("config", {})) != _without_cosmetic(full_cfg):
            raise ValueError(f"checkpoint {step} in {workdir} was written with a different config")

    state = {"params": params, "rest": rest, "opt_state": opt_state, "key": key_data}
    found, state, _, skipped = ckpt.restore_newest(state, belongs)
    params, rest, opt_state, key_data = state["params"], state["rest"], state["opt_state"], state["key"]
    start = found or 0
    if is_main:
        _check_config(workdir, full_cfg, resuming=found is not None)
    key = jax.random.wrap_key_data(key_data)

    step_fn = make_train_step(graphdef, task.loss_fn, optimizer, schedule, accum_steps=cfg.optim.accum_steps, mesh=mesh)
    bsh = parallel.batch_sharding(mesh, batch_axis=1)
    logger = RunLogger(
        workdir, total_steps=total, start_step=start, progress=cfg.progress, tensorboard=cfg.tensorboard, enabled=is_main
    )
    for step, why in skipped:
        note = f"checkpoint {step} does not read back ({why}); set aside in {ckpt.directory}-skipped/{step}"
        logger.log_event(start, {"skipped_checkpoint": step, "reason": why})
        if is_main:
            print(f"resume: {note}; resuming from {f'checkpoint {start}' if found else 'the start'}", file=sys.stderr)
    prefetch = Prefetcher(lambda s: _host_batch(task.data, cfg, s, rows), range(start, total), cfg.prefetch)
    last: dict[str, float] = {}
    t_last, steps_since = time.perf_counter(), 0
    done, interrupted = start, False
    try:
        for s, host in prefetch:
            batch = parallel.put_batch(host, bsh, global_batch=cfg.batch_size, batch_axis=1)
            params, rest, opt_state, metrics = step_fn(params, rest, opt_state, batch, key, jnp.int32(s))
            done, steps_since = s + 1, steps_since + 1
            if s == start:
                # the first call compiles: report it apart and keep it out of the throughput
                jax.block_until_ready(metrics)
                now = time.perf_counter()
                logger.log_event(done, {"first_step_s": now - t_last})
                t_last, steps_since = now, 0
            if done % cfg.log_every == 0 or done == total:
                last = {k: float(v) for k, v in jax.device_get(metrics).items()}
                now = time.perf_counter()
                sps = samples_per_step * steps_since / (now - t_last) if steps_since else float("nan")
                logger.log_train(done, last, samples_per_s=sps)
                t_last, steps_since = now, 0
            val = None
            if task.validate is not None and cfg.val_every and (done % cfg.val_every == 0 or done == total):
                val = {k: float(v) for k, v in task.validate(merge_model(graphdef, params, rest, train=False), done).items()}
                logger.log_val(done, val)
            if done % cfg.ckpt_every == 0 or done == total or val is not None:
                meta = {
                    "step": done,
                    "epoch": done // steps_per_epoch,
                    "index_in_epoch": done % steps_per_epoch,
                    "samples_seen": done * samples_per_step,
                    "seed": cfg.seed,
                    "metrics": val,
                    "config": full_cfg,
                }
                state = {"params": params, "rest": rest, "opt_state": opt_state, "key": key_data}
                ckpt.save(done, state, meta, val)
            logger.advance()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        prefetch.close()
        if interrupted:
            ckpt.wait()  # a checkpoint being written when Ctrl-C came completes first
            newest = ckpt.latest_step()
        ckpt.close()
        logger.close()
    if interrupted:
        raise TrainingInterrupted(done, newest, workdir)
    return TrainResult(
        model=merge_model(graphdef, params, rest, train=False),
        params=params,
        rest=rest,
        step=total,
        start_step=start,
        last_metrics=last,
    )
