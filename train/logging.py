"""Run logging: metrics.jsonl (one line per log step), optional TensorBoard, a tqdm bar.

Only process 0 writes. Each JSONL line: {"step", "time" (s since the run started in this
process), "samples_per_s" (since the previous log line, first update excluded; null when the
window held only the first update), "lr", "grad_norm", "loss", <loss terms>...}; validation
lines carry {"step", "time", "val/<name>": ...}; one line {"step", "time", "first_step_s"} per
process start gives the compile + first-update time. On resume the lines past the restored step (written by the
killed run after its last checkpoint) are dropped, so the file reads as one uninterrupted run.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

from onepose_jax.ops.files import atomic_write_text


def _summary_writer(logdir: Path) -> Any | None:
    """A TensorBoard SummaryWriter if tensorboardX or torch's tensorboard is importable, else None."""
    try:
        from tensorboardX import SummaryWriter  # type: ignore[import-not-found]
    except ImportError:
        try:
            from torch.utils.tensorboard import SummaryWriter  # type: ignore[import-not-found]
        except ImportError:
            return None
    return SummaryWriter(str(logdir))


def read_jsonl(path: str | os.PathLike) -> list[tuple[str, dict]]:
    """(line, record) of each whole line of a metrics file, in order; blank lines and a line cut by SIGKILL
    mid-write are skipped, so a running or killed run reads cleanly."""
    out = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        try:
            out.append((line, json.loads(line)))
        except json.JSONDecodeError:
            continue
    return out


def truncate_jsonl(path: str | os.PathLike, *, max_step: int) -> None:
    """Keep only the lines of a metrics file whose "step" is <= max_step (atomic rewrite)."""
    path = Path(path)
    if not path.exists():
        return
    kept = [line for line, rec in read_jsonl(path) if int(rec.get("step", -1)) <= max_step]
    atomic_write_text(path, "".join(k + "\n" for k in kept))


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


class RunLogger:
    """Writes metrics of the steps the loop logs; a no-op on processes other than 0.

    total_steps/start_step size the progress bar (ETA from tqdm's rate); progress=False hides it.
    """

    def __init__(
        self,
        workdir: str | os.PathLike,
        *,
        total_steps: int,
        start_step: int,
        progress: bool,
        tensorboard: bool,
        enabled: bool = True,
    ) -> None:
        self.enabled = enabled
        self.path = Path(workdir) / "metrics.jsonl"
        self.t0 = time.perf_counter()
        self._file = None
        self._tb = None
        self._bar = None
        if not enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        truncate_jsonl(self.path, max_step=start_step)
        self._file = open(self.path, "a")
        if tensorboard:
            self._tb = _summary_writer(Path(workdir) / "tensorboard")
        if progress:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total_steps, initial=start_step, unit="step", dynamic_ncols=True)

    @property
    def has_tensorboard(self) -> bool:
        """Whether a TensorBoard writer is active."""
        return self._tb is not None

    def _write(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def log_train(self, step: int, metrics: dict[str, float], *, samples_per_s: float) -> None:
        """One training line for update `step` (metrics: loss, terms, lr, grad_norm)."""
        if not self.enabled:
            return
        rec = {"step": step, "time": round(time.perf_counter() - self.t0, 4), "samples_per_s": _finite(samples_per_s)}
        rec.update({k: _finite(float(v)) for k, v in metrics.items()})
        self._write(rec)
        if self._tb is not None:
            for k, v in metrics.items():
                self._tb.add_scalar(f"train/{k}", float(v), step)
            if math.isfinite(samples_per_s):
                self._tb.add_scalar("train/samples_per_s", samples_per_s, step)
        if self._bar is not None:
            self._bar.set_postfix(loss=f"{float(metrics['loss']):.4g}", sps=f"{samples_per_s:.1f}", refresh=False)

    def log_val(self, step: int, metrics: dict[str, float]) -> None:
        """One validation line: the callback's metrics prefixed with 'val/'."""
        if not self.enabled:
            return
        rec = {"step": step, "time": round(time.perf_counter() - self.t0, 4)}
        rec.update({f"val/{k}": _finite(float(v)) for k, v in metrics.items()})
        self._write(rec)
        if self._tb is not None:
            for k, v in metrics.items():
                self._tb.add_scalar(f"val/{k}", float(v), step)

    def log_event(self, step: int, values: dict[str, float | str]) -> None:
        """A line of other figures at `step` (e.g. first_step_s: compile + first update, seconds; a skipped
        checkpoint and why)."""
        if not self.enabled:
            return
        rec = {"step": step, "time": round(time.perf_counter() - self.t0, 4)}
        rec.update({k: v if isinstance(v, str) else _finite(float(v)) for k, v in values.items()})
        self._write(rec)

    def advance(self, n: int = 1) -> None:
        """Move the progress bar by n steps."""
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        """Flush and close every sink."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._bar is not None:
            self._bar.close()
            self._bar = None
