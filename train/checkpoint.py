"""Checkpoints with orbax CheckpointManager: atomic, last N plus the best, exact resume.

Layout under `<workdir>/checkpoints/<step>/`:
  state/   params, rest (BatchStat, ...), opt_state, key (uint32 key data), as an orbax pytree
  meta/    JSON: step, epoch, index in epoch, samples seen, validation metrics, the exact config
orbax writes each step into a temporary folder and renames it when complete, so a run killed
mid-save leaves either the previous checkpoints or a complete new one (never a partial one).
The data order is a pure function of (seed, step), so the step alone restores the iterator.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as ocm


class Checkpointer:
    """Saves and restores the training state of one run directory.

    keep_last: most recent checkpoints kept; best_metric/best_mode: additionally keep the one
    checkpoint with the best value of that validation metric ("min" or "max"); None = no best.
    asynchronous: orbax copies arrays to host during save() and writes them in the background.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        keep_last: int,
        best_metric: str | None = None,
        best_mode: str = "min",
        asynchronous: bool = True,
    ) -> None:
        self.directory = Path(directory).absolute()
        self.best_metric = best_metric
        self.best_mode = best_mode
        policies: list[Any] = [ocm.LatestN(n=keep_last)]
        if best_metric is not None:
            policies.append(
                ocm.BestN(
                    get_metric_fn=lambda m: float(m[best_metric]),
                    # BestN keeps the largest after sorting; reverse for "min"
                    reverse=best_mode == "min",
                    n=1,
                    keep_checkpoints_without_metrics=False,
                )
            )
        options = ocp.CheckpointManagerOptions(
            preservation_policy=ocm.AnyPreservationPolicy(policies),
            enable_async_checkpointing=asynchronous,
            create=True,
            cleanup_tmp_directories=True,
        )
        self._mgr = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

    def save(self, step: int, state: dict[str, Any], meta: dict[str, Any], metrics: dict[str, float] | None) -> None:
        """Save `state` (pytree of arrays) and `meta` (JSON-able) as checkpoint `step`.

        metrics: validation metrics of this step (used to rank the best), or None.
        """
        if self.best_metric is not None and metrics is not None and self.best_metric not in metrics:
            raise KeyError(f"best_metric {self.best_metric!r} not among validation metrics {sorted(metrics)}")
        clean = None if metrics is None else {k: float(v) for k, v in metrics.items()}
        self._mgr.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            metrics=clean,
            force=True,
        )

    def latest_step(self) -> int | None:
        """Newest complete checkpoint, or None."""
        return self._mgr.latest_step()

    def all_steps(self) -> list[int]:
        """Steps of every complete checkpoint kept, ascending."""
        return sorted(self._mgr.all_steps())

    def best_step(self) -> int | None:
        """Step of the kept checkpoint with the best `best_metric`, or None."""
        if self.best_metric is None:
            return None
        scored = []
        for s in self.all_steps():
            m = self.read_meta(s).get("metrics") or {}
            if self.best_metric in m:
                scored.append((float(m[self.best_metric]), s))
        if not scored:
            return None
        return (min if self.best_mode == "min" else max)(scored)[1]

    def read_meta(self, step: int) -> dict[str, Any]:
        """The JSON meta of checkpoint `step`."""
        path = self.directory / str(step) / "meta" / "metadata"
        if not path.exists():
            raise FileNotFoundError(f"checkpoint {step} has no meta at {path}")
        return json.loads(path.read_text())

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, dict[str, Any]]:
        """Read checkpoint `step` into the structure, dtypes and shardings of `abstract_state`.

        abstract_state: a pytree like the saved state (arrays or jax.ShapeDtypeStruct with
        shardings). Raises ValueError naming the checkpoint when the layout differs.
        """
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
        try:
            out = self._mgr.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore())
            )
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(
                f"checkpoint {self.directory / str(step)} cannot be restored into this model/optimiser: {err}"
            ) from err
        return out.state, out.meta

    def restore_newest(
        self, abstract_state: Any, check_meta: Callable[[int, dict[str, Any]], None]
    ) -> tuple[int | None, Any, dict[str, Any] | None, list[tuple[int, str]]]:
        """Restore the newest checkpoint that reads back, newest first.

        check_meta(step, meta) raises for a checkpoint that reads but does not belong to this run (another
        config): that error propagates, since an older checkpoint of the same folder would not belong either.
        A checkpoint whose meta or arrays do not read back (truncated, bit-flipped, deleted files) is moved
        to `<directory>-skipped/<step>` (kept for inspection, out of the way of the steps the resumed run
        writes again) and the next older one is tried. Returns (step, state, meta, skipped), with
        skipped = [(step, reason)]; step is None when there is no checkpoint. Raises ValueError naming every
        checkpoint and its problem when none reads back.
        """
        skipped: list[tuple[int, str]] = []
        for step in reversed(self.all_steps()):
            try:
                meta = self.read_meta(step)
            except (OSError, ValueError) as err:  # JSONDecodeError is a ValueError
                skipped.append((step, f"meta unreadable: {err}"))
                continue
            check_meta(step, meta)
            try:
                state, meta = self.restore(step, abstract_state)
            except Exception as err:  # orbax/TensorStore raise many types for a damaged file
                skipped.append((step, _first_line(err)))
                continue
            self._set_aside([s for s, _ in skipped])
            return step, state, meta, skipped
        if skipped:
            listed = "; ".join(f"checkpoint {s}: {why}" for s, why in skipped)
            raise ValueError(f"no checkpoint in {self.directory} reads back ({listed}); "
                             f"remove the folder (or use a new workdir) to start afresh")
        return None, abstract_state, None, []

    def _set_aside(self, steps: list[int]) -> None:
        if not steps:
            return
        aside = self.directory.parent / f"{self.directory.name}-skipped"
        aside.mkdir(parents=True, exist_ok=True)
        for step in steps:
            target = aside / str(step)
            if target.exists():
                shutil.rmtree(target)
            os.replace(self.directory / str(step), target)
        self._mgr.reload()

    def wait(self) -> None:
        """Block until background saves are on disk."""
        self._mgr.wait_until_finished()

    def close(self) -> None:
        """Finish pending saves and release the manager."""
        self._mgr.close()


def _first_line(err: BaseException, limit: int = 300) -> str:
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return text if len(text) <= limit else text[:limit] + "..."
