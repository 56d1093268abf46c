"""Exact resume after SIGKILL or Ctrl-C, checkpoint retention (last N + best) and layout errors.

Run as a script (`python test_resume.py WORKDIR SLEEP`) this file is the tiny training run the
tests start in a subprocess.
"""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.train.checkpoint import Checkpointer
from onepose_jax.train.config import OptimConfig, TrainConfig
from onepose_jax.train.loop import Task, TrainingInterrupted, train

TOTAL = 24  # 48 examples / (4 x accum 2) = 6 steps per epoch, 4 epochs
GATE_STEP = 4  # the first checkpoint is step 3 (ckpt_every 3)


class Net(nnx.Module):
    def __init__(self, rngs):
        self.l1 = nnx.Linear(3, 8, rngs=rngs)
        self.bn = nnx.BatchNorm(8, rngs=rngs)
        self.l2 = nnx.Linear(8, 1, rngs=rngs)

    def __call__(self, x):
        return self.l2(jax.nn.relu(self.bn(self.l1(x))))[:, 0]


class Data:
    """y = x.w with per-example noise from the augmentation seed; optional delay per load.

    gate: a file path; the loads of updates after the first checkpoint (step >= GATE_STEP) wait until it exists
    (at most 120 s), so the run is held mid-way, with its first checkpoint written, for as long as a test needs
    to stop it, however loaded the machine (a fixed delay let a busy CI machine finish the run first)."""

    def __init__(self, delay: float = 0.0, gate: str | None = None):
        rng = np.random.default_rng(0)
        self.x = rng.normal(size=(48, 3)).astype(np.float32)
        self.y = self.x @ np.array([1.0, -2.0, 0.5], np.float32)
        self.delay, self.gate = delay, gate

    def __len__(self):
        return len(self.x)

    def load(self, indices, seeds):
        time.sleep(self.delay)
        if self.gate is not None and int(seeds[0][1]) >= GATE_STEP:
            deadline = time.time() + 120
            while not os.path.exists(self.gate) and time.time() < deadline:
                time.sleep(0.05)
        noise = np.array([np.random.default_rng(s).normal() * 0.01 for s in seeds], np.float32)
        return {"x": self.x[indices], "y": self.y[indices] + noise}


def loss_fn(model, batch, key):
    # the key enters the loss so a wrong key after resume changes the result
    drop = jax.random.bernoulli(key, 0.9, batch["y"].shape)
    err = jnp.sum(drop * (model(batch["x"]) - batch["y"]) ** 2) / jnp.maximum(drop.sum(), 1)
    return err, {"mse": err}


def run_config(workdir: str) -> TrainConfig:
    return TrainConfig(
        optim=OptimConfig(lr=1e-2, milestones_epochs=(2,), warmup_steps=4, clip_norm=1.0, accum_steps=2),
        batch_size=4,
        epochs=4,
        seed=3,
        workdir=workdir,
        log_every=1,
        ckpt_every=3,
        keep_last=2,
        val_every=6,
        best_metric="val_mse",
        progress=False,
        tensorboard=False,
    )


def main(workdir: str, delay: float, gate: str | None = None) -> None:
    data = Data(delay, gate)

    def validate(model, step):
        return {"val_mse": float(jnp.mean((model(data.x) - data.y) ** 2))}

    try:
        res = train(Net(nnx.Rngs(0)), Task(loss_fn, data, validate), run_config(workdir), extra_config={"net": "tiny"})
    except TrainingInterrupted as stop:
        print(stop, file=sys.stderr)
        sys.exit(130)
    flat = {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path((res.params, res.rest))}
    np.savez(Path(workdir) / "final.npz", **flat)


def _cmd(workdir, delay, gate=None):
    return [sys.executable, __file__, str(workdir), str(delay)] + ([str(gate)] if gate else [])


def _train_lines(path):
    out = []
    for line in Path(path).read_text().splitlines():
        rec = json.loads(line)
        if "first_step_s" in rec:  # timing of each process start
            continue
        rec.pop("time")
        rec.pop("samples_per_s", None)
        out.append(rec)
    return out


ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    ref = tmp_path_factory.mktemp("ref")
    subprocess.run(_cmd(ref, 0.0), check=True, env=ENV, timeout=300)
    return ref


def _held(workdir) -> bool:
    """The run is held at the gate: update GATE_STEP is logged (so the main thread has left the save of the
    first checkpoint and waits in the data queue) and that checkpoint is finalised (orbax writes
    _CHECKPOINT_METADATA last; the step folder itself exists from the start of the save)."""
    log = workdir / "metrics.jsonl"
    logged = log.is_file() and any(json.loads(line).get("step", 0) >= GATE_STEP and "loss" in line
                                   for line in log.read_text().splitlines() if line.strip())
    ckdir = workdir / "checkpoints"
    done = ckdir.is_dir() and any(p.name.isdigit() and (p / "_CHECKPOINT_METADATA").is_file() for p in ckdir.iterdir())
    return logged and done


def _stop_after_first_checkpoint(workdir, sig):
    """Start the run held after its first checkpoint (`Data.gate`), send `sig` once it is held there (the main
    thread waiting for data, so a SIGINT never lands inside a checkpoint save); returns (process, steps saved,
    stderr). The gate changes when batches are ready, never their content, so the resumed run is bit-exact."""
    gate = workdir.parent / f"{workdir.name}.go"
    proc = subprocess.Popen(_cmd(workdir, 0.0, gate), env=ENV, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not _held(workdir):
        time.sleep(0.02)
    assert proc.poll() is None, "training finished before it could be stopped"
    assert _held(workdir), "the run did not reach its first checkpoint in 240 s"
    proc.send_signal(sig)  # the main thread waits for data (timed waits): it handles the signal at once
    try:
        _, err = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        # every thread's stack (faulthandler, registered in the script), so a stop that hangs says where
        proc.send_signal(signal.SIGUSR1)
        time.sleep(2)
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"the run did not stop within 180 s of signal {sig}; its threads:\n{err[-6000:]}")
    gate.touch()  # nothing waits on it any more
    ckdir = workdir / "checkpoints"
    saved = sorted(int(p.name) for p in ckdir.iterdir() if p.name.isdigit())
    assert saved and max(saved) < TOTAL and not (workdir / "final.npz").exists()
    return proc, saved, err


def _assert_same_final(ref, resumed):
    a, b = np.load(ref / "final.npz"), np.load(resumed / "final.npz")
    assert sorted(a.files) == sorted(b.files) and len(a.files) == 8  # 6 params + BN mean/var
    for name in a.files:
        # same program on the same CPU, restored exact float32 values: bitwise equal
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.slow
def test_sigkill_then_resume_is_bit_exact(tmp_path, reference_run):
    ref, killed = reference_run, tmp_path / "killed"
    proc, _, _ = _stop_after_first_checkpoint(killed, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL

    subprocess.run(_cmd(killed, 0.1), check=True, env=ENV, timeout=300)
    _assert_same_final(ref, killed)
    # identical loss history: the resumed run saw the same batches, keys and lrs
    assert _train_lines(ref / "metrics.jsonl") == _train_lines(killed / "metrics.jsonl")
    ref_steps = [r["step"] for r in _train_lines(ref / "metrics.jsonl") if "loss" in r]
    assert ref_steps == list(range(1, TOTAL + 1))
    cfg = json.loads((killed / "config.json").read_text())
    assert cfg["train"]["fields"]["seed"] == 3 and cfg["extra"] == {"net": "tiny"}


@pytest.mark.slow
def test_ctrl_c_names_the_checkpoint_to_resume_from(tmp_path, reference_run):
    stopped = tmp_path / "stopped"
    proc, saved, err = _stop_after_first_checkpoint(stopped, signal.SIGINT)
    assert proc.returncode == 130, err
    assert f"resumes from checkpoint {max(saved)}" in err, err
    subprocess.run(_cmd(stopped, 0.0), check=True, env=ENV, timeout=300)
    _assert_same_final(reference_run, stopped)


def test_train_cli_reports_an_interrupt_and_exits_130(monkeypatch, capsys, tmp_path):
    import onepose_jax.train.loop as loop
    from onepose_jax.cli import train as train_cli

    def interrupted(*args, **kwargs):
        raise TrainingInterrupted(7, 6, tmp_path)

    monkeypatch.setattr(loop, "train", interrupted)
    assert train_cli._run_training(None, None, run_config(str(tmp_path)), {}) == 130
    err = capsys.readouterr().err
    assert "interrupted after step 7" in err and "resumes from checkpoint 6" in err and "same command" in err


def test_keeps_last_n_and_best(tmp_path):
    ck = Checkpointer(tmp_path / "ck", keep_last=2, best_metric="err", best_mode="min", asynchronous=False)
    state = {"w": jnp.arange(3.0)}
    errs = {2: 0.5, 4: 0.1, 6: 0.3, 8: 0.4}
    for s in range(1, 10):
        m = {"err": errs[s]} if s in errs else None
        ck.save(s, {"w": state["w"] + s}, {"step": s, "metrics": m}, m)
    ck.wait()
    assert ck.all_steps() == [4, 8, 9]
    assert ck.best_step() == 4
    restored, meta = ck.restore(4, state)
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.arange(3.0) + 4)
    assert meta == {"step": 4, "metrics": {"err": 0.1}}
    ck.close()

    ckmax = Checkpointer(tmp_path / "ckmax", keep_last=1, best_metric="acc", best_mode="max", asynchronous=False)
    for s, acc in ((1, 0.2), (2, 0.9), (3, 0.5), (4, 0.1)):
        ckmax.save(s, state, {"step": s, "metrics": {"acc": acc}}, {"acc": acc})
    assert ckmax.all_steps() == [2, 4] and ckmax.best_step() == 2
    with pytest.raises(KeyError, match="best_metric 'acc'"):
        ckmax.save(5, state, {"step": 5}, {"other": 1.0})
    ckmax.close()


def test_restore_with_wrong_layout_names_the_checkpoint(tmp_path):
    ck = Checkpointer(tmp_path / "ck", keep_last=1, asynchronous=False)
    ck.save(1, {"w": jnp.zeros(3)}, {"step": 1}, None)
    with pytest.raises(ValueError, match="cannot be restored"):
        ck.restore(1, {"w": jnp.zeros(3), "extra": jnp.zeros(2)})
    ck.close()


def test_resume_with_other_config_is_refused(tmp_path):
    data = Data()
    cfg = dataclasses.replace(run_config(str(tmp_path)), epochs=1, val_every=0, best_metric=None)
    train(Net(nnx.Rngs(0)), Task(loss_fn, data), cfg)
    with pytest.raises(ValueError, match="different config"):
        train(Net(nnx.Rngs(0)), Task(loss_fn, data), dataclasses.replace(cfg, seed=4))
    # cosmetic fields may change
    res = train(Net(nnx.Rngs(0)), Task(loss_fn, data), dataclasses.replace(cfg, log_every=5))
    assert res.start_step == res.step == 6
    # the config recorded in the checkpoint is checked too, even without config.json
    (tmp_path / "config.json").unlink()
    with pytest.raises(ValueError, match="checkpoint 6 .* different config"):
        train(Net(nnx.Rngs(0)), Task(loss_fn, data), dataclasses.replace(cfg, seed=4))



def _quick_config(workdir) -> TrainConfig:
    """12 steps, a checkpoint every 3, the last three kept, no validation: seconds, in-process."""
    return dataclasses.replace(run_config(str(workdir)), epochs=2, val_every=0, best_metric=None, keep_last=3)


def _final(res) -> dict[str, np.ndarray]:
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path((res.params, res.rest))}


def _damage(step_dir: Path, part: str) -> None:
    if part == "arrays":  # every array file cut to half its length (a disk that filled mid-write, a bad copy)
        for f in [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"]:
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    else:  # the JSON meta truncated
        f = step_dir / "meta" / "metadata"
        f.write_text(f.read_text()[:10])


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("quick")
    return _final(train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), _quick_config(work)))


@pytest.mark.parametrize("part", ["arrays", "meta"])
def test_resume_skips_a_damaged_newest_checkpoint(tmp_path, quick_run, capsys, part):
    """The newest checkpoint does not read back: resume falls back to the previous kept one, says which it
    skipped and why, sets the damaged one aside, and ends exactly where an undamaged run ends."""
    cfg = _quick_config(tmp_path)
    train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), cfg)
    _damage(tmp_path / "checkpoints" / "12", part)
    capsys.readouterr()
    res = train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), cfg)
    err = capsys.readouterr().err
    assert res.start_step == 9 and res.step == 12
    assert "checkpoint 12 does not read back" in err and "resuming from checkpoint 9" in err, err
    assert (tmp_path / "checkpoints-skipped" / "12").is_dir()
    assert sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit()) == [6, 9, 12]
    events = [json.loads(s) for s in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [e["skipped_checkpoint"] for e in events if "skipped_checkpoint" in e] == [12]
    final = _final(res)
    for name, value in quick_run.items():
        np.testing.assert_array_equal(final[name], value, err_msg=name)


def test_resume_with_no_readable_checkpoint_names_each(tmp_path):
    cfg = _quick_config(tmp_path)
    train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), cfg)
    for step in (6, 9, 12):
        _damage(tmp_path / "checkpoints" / str(step), "meta" if step == 9 else "arrays")
    with pytest.raises(ValueError, match=r"no checkpoint in .* reads back \(checkpoint 12: .*; checkpoint 9: meta "
                                         r"unreadable.*; checkpoint 6: .*\); remove the folder"):
        train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), cfg)


def test_a_failed_start_does_not_block_its_corrected_rerun(tmp_path):
    """config.json of a start that failed before its first checkpoint (here: its data failed to load) is
    replaced by the corrected command's; once checkpoints exist, a different config is still refused."""

    class Broken(Data):
        def load(self, indices, seeds):
            raise OSError("capture unreadable")

    cfg = _quick_config(tmp_path)
    with pytest.raises(RuntimeError, match="data loading failed .* capture unreadable"):
        train(Net(nnx.Rngs(0)), Task(loss_fn, Broken()), dataclasses.replace(cfg, batch_size=2))
    assert (tmp_path / "config.json").exists() and not any((tmp_path / "checkpoints").glob("[0-9]*"))
    res = train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), cfg)
    assert res.start_step == 0 and res.step == 12
    assert json.loads((tmp_path / "config.json").read_text())["train"]["fields"]["batch_size"] == 4
    with pytest.raises(ValueError, match="different config"):
        train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), dataclasses.replace(cfg, batch_size=2))


def test_a_moved_run_folder_resumes(tmp_path, quick_run):
    first = tmp_path / "first"
    cfg = _quick_config(first)
    train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), cfg)
    shutil.rmtree(first / "checkpoints" / "12")
    moved = tmp_path / "elsewhere" / "run"
    moved.parent.mkdir()
    os.replace(first, moved)
    res = train(Net(nnx.Rngs(0)), Task(loss_fn, Data()), dataclasses.replace(cfg, workdir=str(moved)))
    assert res.start_step == 9
    final = _final(res)
    for name, value in quick_run.items():
        np.testing.assert_array_equal(final[name], value, err_msg=name)


if __name__ == "__main__":
    import faulthandler

    faulthandler.register(signal.SIGUSR1, all_threads=True)  # where a stuck run waits (see _stop_after_...)
    # Ctrl-C as at a terminal, whoever started the test run: a shell starts background jobs with SIGINT
    # ignored (SIG_IGN), children inherit that, and Python then installs no KeyboardInterrupt handler, so
    # the Ctrl-C test's run would never see its SIGINT (it hung so under `nohup .ci/run &`)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    main(sys.argv[1], float(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else None)
