"""The trainer as two processes (jax.distributed over two local CPU processes, gloo collectives): the run
gives the losses, validation figures and checkpoints of one process over two devices, writes each checkpoint
and log line once, and resumes exactly after its last checkpoint is lost."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
STEPS = 6


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _run(workdir: Path, processes: int) -> None:
    """`processes` workers of tests/train/_multiprocess_worker on one CPU device each, or (1) one process
    on two CPU devices."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") or k == "JAX_COMPILATION_CACHE_DIR"}
    env["JAX_PLATFORMS"] = "cpu"
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
    if processes == 1:
        flags.append("--xla_force_host_platform_device_count=2")
    env["XLA_FLAGS"] = " ".join(flags)
    cmd = [sys.executable, "-m", "tests.train._multiprocess_worker", str(workdir), str(STEPS)]
    if processes == 1:
        procs = [subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)]
    else:
        port = _free_port()
        procs = [subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  env={**env, "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
                                       "JAX_NUM_PROCESSES": str(processes), "JAX_PROCESS_ID": str(i)})
                 for i in range(processes)]
    for p in procs:
        out, _ = p.communicate(timeout=300)
        assert p.returncode == 0, out.decode()[-3000:]


def _log(workdir: Path) -> list[dict]:
    return [json.loads(s) for s in (workdir / "metrics.jsonl").read_text().splitlines()]


def _losses(lines):
    return {ln["step"]: ln["loss"] for ln in lines if "loss" in ln}


def _vals(lines):
    return {ln["step"]: ln["val/val_mse"] for ln in lines if "val/val_mse" in ln}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("mp")
    _run(root / "one", 1)
    _run(root / "two", 2)
    return root


@pytest.mark.slow
def test_two_processes_train_as_one_process_on_two_devices(runs):
    one, two = _log(runs / "one"), _log(runs / "two")
    assert sorted(_losses(two)) == list(range(1, STEPS + 1)) and sorted(_vals(two)) == [2, 4, 6]
    # the same per-device work; only the gradient all-reduce differs (gloo across processes, in-process
    # across devices), i.e. the order of one float32 sum of two terms: equal to float32 round-off. A process
    # loading the wrong rows, a missing all-reduce or a per-process optimiser step differs in the first digit.
    np.testing.assert_allclose(list(_losses(two).values()), list(_losses(one).values()), rtol=1e-5)
    np.testing.assert_allclose(list(_vals(two).values()), list(_vals(one).values()), rtol=1e-5)
    # written once: one line per step and event (process 0 logs), one checkpoint per save
    steps = [ln["step"] for ln in two if "loss" in ln]
    assert steps == sorted(set(steps))
    assert sorted(int(p.name) for p in (runs / "two" / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4, 6]


@pytest.mark.slow
def test_two_processes_resume_exactly(runs, tmp_path):
    work = tmp_path / "two"
    shutil.copytree(runs / "two", work)
    shutil.rmtree(work / "checkpoints" / str(STEPS))  # the last checkpoint lost: resume from step 4
    before = _log(runs / "two")
    _run(work, 2)
    after = _log(work)
    # the log is cut back to the resumed step and continued: each step once, steps 5 and 6 run again
    steps = [ln["step"] for ln in after if "loss" in ln]
    assert steps == list(range(1, STEPS + 1))
    assert [ln["step"] for ln in after if "first_step_s" in ln] == [1, 5]  # the second start compiled at step 5
    assert _losses(after) == _losses(before)  # bit-exact, the resumed steps included
    assert _vals(after) == _vals(before)
    assert sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4, 6]
