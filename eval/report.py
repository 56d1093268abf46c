"""Evaluation results as data: per-frame records, aggregation, JSON/CSV files and a text table.

Aggregation follows the reference (SPEC.md section 4, `metric_utils.py:aggregate_metrics` then
`inference.py`): each success rate is the mean over an object's frames, and the headline number is
the mean of those per-object means. The pooled mean over all frames is reported beside it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from onepose_jax.eval import metrics as M
from onepose_jax.ops.files import atomic_write_bytes  # also used as R.atomic_write_bytes by eval/pictures


@dataclass(frozen=True)
class FrameResult:
    """One evaluated query frame.

    T_est / T_gt: `T_cam_obj` 4x4 (object -> camera, metres); T_est is None when no pose was found,
    and `failure` then says why (e.g. "too few matches", "PnP failed").
    errors: "R_err_deg", "t_err_cm" always; "add_m" (or "adds_m" for symmetric objects) and
    "proj2d_px" where a model was given; inf for a failed frame.
    diameter_m: object diameter for the ADD(-S) threshold, or None.
    timings: stage name -> seconds.
    """

    object: str
    sequence: str
    frame: str
    T_gt: np.ndarray
    T_est: np.ndarray | None = None
    failure: str | None = None
    errors: dict[str, float] = field(default_factory=dict)
    diameter_m: float | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def failed(self) -> bool:
        return self.T_est is None


def evaluate_frame(
    object: str,
    sequence: str,
    frame: str,
    T_gt: np.ndarray,
    T_est: np.ndarray | None,
    failure: str | None = None,
    model_points: np.ndarray | None = None,
    diameter_m: float | None = None,
    symmetric: bool = False,
    K_full: np.ndarray | None = None,
    timings: dict[str, float] | None = None,
) -> FrameResult:
    """Compute a frame's errors and wrap them in a FrameResult.

    model_points [N, 3] (object frame, m) enables ADD (ADD-S if `symmetric`) and, with the full-image
    K_full (3, 3), Proj2D. A missing estimate without a `failure` reason is recorded as "no pose".
    """
    R_err, t_err = M.pose_errors(T_est, T_gt)
    errors = {"R_err_deg": R_err, "t_err_cm": t_err}
    if model_points is not None:
        key, fn = ("adds_m", M.adds_error) if symmetric else ("add_m", M.add_error)
        errors[key] = fn(model_points, T_est, T_gt)
        if K_full is not None:
            errors["proj2d_px"] = M.proj2d_error(model_points, T_est, T_gt, K_full)
    if T_est is None and failure is None:
        failure = "no pose"
    return FrameResult(
        object=object,
        sequence=sequence,
        frame=frame,
        T_gt=np.asarray(T_gt, np.float64),
        T_est=None if T_est is None else np.asarray(T_est, np.float64),
        failure=failure,
        errors=errors,
        diameter_m=diameter_m,
        timings=dict(timings or {}),
    )


def frame_successes(fr: FrameResult, th: M.Thresholds = M.REFERENCE_THRESHOLDS) -> dict[str, float]:
    """Per-frame success indicators (1.0 / 0.0) for every metric the frame has; failed frames give 0."""
    e = fr.errors
    if not fr.failed and not {"R_err_deg", "t_err_cm"} <= e.keys():
        raise ValueError(f"frame {fr.object}/{fr.sequence}/{fr.frame} has a pose but no R_err_deg/t_err_cm")
    out = {}
    for k in th.cm_degree:
        ok = not fr.failed and M.cm_degree_success(e["R_err_deg"], e["t_err_cm"], k)
        out[f"{k:g}cm{k:g}deg"] = float(ok)
    for key, name in (("add_m", "ADD"), ("adds_m", "ADD-S")):
        if key in e:
            if fr.diameter_m is None:
                raise ValueError(f"frame {fr.object}/{fr.sequence}/{fr.frame} has {key} but no diameter_m")
            ok = not fr.failed and e[key] < th.add_fraction * fr.diameter_m
            out[f"{name}@{th.add_fraction:g}d"] = float(ok)
    if "proj2d_px" in e:
        out[f"Proj2D@{th.proj2d_px:g}px"] = float(not fr.failed and e["proj2d_px"] < th.proj2d_px)
    return out


@dataclass(frozen=True)
class Summary:
    """Aggregated success rates: per object (mean over its frames), their mean, and the pooled mean."""

    per_object: dict[str, dict[str, float]]
    mean_over_objects: dict[str, float]
    pooled: dict[str, float]
    frames_per_object: dict[str, int]
    failed_per_object: dict[str, int]
    mean_time_s: dict[str, float]  # per object, mean total time per frame (sum of timings)


def summarize(frames: Sequence[FrameResult], th: M.Thresholds = M.REFERENCE_THRESHOLDS) -> Summary:
    """Aggregate frames: per object the mean over its frames, then the mean over objects (SPEC.md 4).

    A metric missing for some frames of an object (e.g. ADD without a model) is averaged over the
    frames that have it.
    """
    if not frames:
        raise ValueError("no frames to summarize")
    by_obj: dict[str, list[dict[str, float]]] = {}
    times: dict[str, list[float]] = {}
    failed: dict[str, int] = {}
    for fr in frames:
        by_obj.setdefault(fr.object, []).append(frame_successes(fr, th))
        times.setdefault(fr.object, []).append(float(sum(fr.timings.values())))
        failed[fr.object] = failed.get(fr.object, 0) + int(fr.failed)
    per_object = {obj: _mean_dicts(rows) for obj, rows in by_obj.items()}
    all_rows = [row for rows in by_obj.values() for row in rows]
    return Summary(
        per_object=per_object,
        mean_over_objects=_mean_dicts(list(per_object.values())),
        pooled=_mean_dicts(all_rows),
        frames_per_object={obj: len(rows) for obj, rows in by_obj.items()},
        failed_per_object=failed,
        mean_time_s={obj: float(np.mean(t)) for obj, t in times.items()},
    )


def _mean_dicts(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    keys = list(dict.fromkeys(k for row in rows for k in row))
    return {k: float(np.mean([row[k] for row in rows if k in row])) for k in keys}


# ---------------------------------------------------------------- files


def _num(x: float) -> float | None:
    # JSON has no inf/NaN: a failed frame's errors are written as null and read back as inf.
    return float(x) if math.isfinite(x) else None


def _frame_to_json(fr: FrameResult) -> dict:
    d = asdict(fr)
    d["T_gt"] = fr.T_gt.tolist()
    d["T_est"] = None if fr.T_est is None else fr.T_est.tolist()
    d["errors"] = {k: _num(v) for k, v in fr.errors.items()}
    return d


def _frame_from_json(d: dict, where: str) -> FrameResult:
    try:
        return FrameResult(
            object=str(d["object"]),
            sequence=str(d["sequence"]),
            frame=str(d["frame"]),
            T_gt=np.asarray(d["T_gt"], np.float64),
            T_est=None if d["T_est"] is None else np.asarray(d["T_est"], np.float64),
            failure=d.get("failure"),
            errors={k: math.inf if v is None else float(v) for k, v in d.get("errors", {}).items()},
            diameter_m=d.get("diameter_m"),
            timings={k: float(v) for k, v in d.get("timings", {}).items()},
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{where}: malformed frame record ({exc!r})") from exc


def write_json(
    path: str | os.PathLike, frames: Sequence[FrameResult], th: M.Thresholds = M.REFERENCE_THRESHOLDS
) -> None:
    """Write frames, their summary and the thresholds used to one JSON file (atomically)."""
    s = summarize(frames, th)
    doc = {
        "thresholds": asdict(th),
        "summary": asdict(s),
        "frames": [_frame_to_json(fr) for fr in frames],
    }
    atomic_write_bytes(path, json.dumps(doc, indent=1, allow_nan=False).encode())


def read_json(path: str | os.PathLike) -> list[FrameResult]:
    """Read the frames of a results JSON written by `write_json`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results file not found: {path}")
    try:
        doc = json.loads(path.read_text())
        records = doc["frames"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a results JSON ({exc!r})") from exc
    return [_frame_from_json(d, f"{path} frame {i}") for i, d in enumerate(records)]


_CSV_FIXED = ["object", "sequence", "frame", "failed", "failure", "diameter_m"]


def write_csv(path: str | os.PathLike, frames: Sequence[FrameResult]) -> None:
    """One row per frame: ids, failure, errors, timings (`time_<stage>`), poses as 16 row-major numbers."""
    err_keys = list(dict.fromkeys(k for fr in frames for k in fr.errors))
    time_keys = list(dict.fromkeys(k for fr in frames for k in fr.timings))
    header = _CSV_FIXED + err_keys + [f"time_{k}" for k in time_keys] + ["T_gt", "T_est"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for fr in frames:
        w.writerow(
            [fr.object, fr.sequence, fr.frame, int(fr.failed), fr.failure or "", _blank(fr.diameter_m)]
            + [_blank(fr.errors.get(k)) for k in err_keys]
            + [_blank(fr.timings.get(k)) for k in time_keys]
            + [" ".join(repr(float(x)) for x in fr.T_gt.ravel())]
            + ["" if fr.T_est is None else " ".join(repr(float(x)) for x in fr.T_est.ravel())]
        )
    atomic_write_bytes(path, buf.getvalue().encode())


def _blank(x: float | None) -> str:
    return "" if x is None else repr(float(x))


def read_csv(path: str | os.PathLike) -> list[FrameResult]:
    """Read frames back from `write_csv` output (missing cells are absent metrics; 'inf' stays inf)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results file not found: {path}")
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    frames = []
    for i, r in enumerate(rows):
        try:
            err_keys = [k for k in r if k not in _CSV_FIXED + ["T_gt", "T_est"] and not k.startswith("time_")]
            frames.append(
                FrameResult(
                    object=r["object"],
                    sequence=r["sequence"],
                    frame=r["frame"],
                    T_gt=np.array(r["T_gt"].split(), np.float64).reshape(4, 4),
                    T_est=None
                    if r["T_est"] == ""
                    else np.array(r["T_est"].split(), np.float64).reshape(4, 4),
                    failure=r["failure"] or None,
                    errors={k: float(r[k]) for k in err_keys if r[k] != ""},
                    diameter_m=None if r["diameter_m"] == "" else float(r["diameter_m"]),
                    timings={k[5:]: float(r[k]) for k in r if k.startswith("time_") and r[k] != ""},
                )
            )
        except (KeyError, ValueError, AttributeError) as exc:
            raise ValueError(f"{path}: malformed row {i + 2} ({exc!r})") from exc
    return frames


def format_table(summary: Summary) -> str:
    """Fixed-width text table: one row per object, then the mean over objects and the pooled mean."""
    metrics = list(summary.mean_over_objects)
    name_w = max([len("mean over objects")] + [len(o) for o in summary.per_object])
    col_w = max([9] + [len(m) for m in metrics])
    head = f"{'object':<{name_w}}  {'frames':>6}  {'failed':>6}  " + "  ".join(
        f"{m:>{col_w}}" for m in metrics
    )
    head += f"  {'ms/frame':>8}"
    lines = [head, "-" * len(head)]

    def row(name: str, vals: dict[str, float], n: str, f: str, ms: str) -> str:
        cells = "  ".join(
            f"{100 * vals[m]:>{col_w - 1}.1f}%" if m in vals else f"{'-':>{col_w}}" for m in metrics
        )
        return f"{name:<{name_w}}  {n:>6}  {f:>6}  {cells}  {ms:>8}".rstrip()

    for obj, vals in summary.per_object.items():
        ms = f"{1000 * summary.mean_time_s[obj]:.1f}"
        lines.append(
            row(obj, vals, str(summary.frames_per_object[obj]), str(summary.failed_per_object[obj]), ms)
        )
    lines.append("-" * len(head))
    n_all = sum(summary.frames_per_object.values())
    f_all = sum(summary.failed_per_object.values())
    lines.append(row("mean over objects", summary.mean_over_objects, str(n_all), str(f_all), ""))
    lines.append(row("pooled frames", summary.pooled, str(n_all), str(f_all), ""))
    return "\n".join(lines)


def methods_table(summaries: dict[str, Summary]) -> str:
    """Fixed-width text table of several methods on the same frames: one row per method with its mean over
    objects of each success rate, its frames and failures, and its mean time per frame (mean over objects)."""
    if not summaries:
        raise ValueError("no summaries to tabulate")
    metrics = list(next(iter(summaries.values())).mean_over_objects)
    name_w = max([len("method")] + [len(m) for m in summaries])
    col_w = max([9] + [len(m) for m in metrics])
    head = f"{'method':<{name_w}}  {'frames':>6}  {'failed':>6}  " + "  ".join(f"{m:>{col_w}}" for m in metrics)
    lines = [head + f"  {'ms/frame':>8}", "-" * (len(head) + 10)]
    for method, s in summaries.items():
        cells = "  ".join(f"{100 * s.mean_over_objects[m]:>{col_w - 1}.1f}%" if m in s.mean_over_objects
                          else f"{'-':>{col_w}}" for m in metrics)
        ms = 1000 * float(np.mean(list(s.mean_time_s.values())))
        lines.append(f"{method:<{name_w}}  {sum(s.frames_per_object.values()):>6}  "
                     f"{sum(s.failed_per_object.values()):>6}  {cells}  {ms:>8.1f}")
    return "\n".join(lines)


def write_report(
    out_dir: str | os.PathLike, frames: Iterable[FrameResult], th: M.Thresholds = M.REFERENCE_THRESHOLDS
) -> Summary:
    """Write results.json, results.csv and summary.txt (the table) to `out_dir`; returns the summary."""
    frames = list(frames)
    out_dir = Path(out_dir)
    s = summarize(frames, th)
    write_json(out_dir / "results.json", frames, th)
    write_csv(out_dir / "results.csv", frames)
    atomic_write_bytes(out_dir / "summary.txt", (format_table(s) + "\n").encode())
    return s
