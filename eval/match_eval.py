"""LoFTR against SIFT on held-out pairs: the pipeline behind `onepose evaluate`.

`nets.pretrained.load_network("loftr", weights)` (a checkpoint folder or the shipped weights) -> `make_matchers`
(one LoFTR per coarse threshold, SIFT) -> `pair_sets` (rendered pairs of held-out captures, homographies of held-out photographs,
the Middlebury stereo pair) -> `run_match_eval`: every matcher on the same pairs
(`match_quality.evaluate_matchers`), rendered pairs broken down per object and texture class, the first
rendered pair of each object drawn, and the tables (docs/match_quality.md). `render_objects` also
serves `onepose demo` and `onepose evaluate-poses`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from onepose_jax.eval import match_quality as mq
from onepose_jax.eval.sift import sift_matcher
from onepose_jax.pose.matchers import Matcher2D2D as Matcher
from onepose_jax.pose.matchers import loftr_matcher


def render_objects(bundled, objects: Sequence, out: str | Path, *, reuse: bool = True,
                   log: Callable[[str], None] | None = None) -> list[tuple[Path, float | None]]:
    """Render bundled `objects` (`data.synth.BundledObject`s of `bundled`) into `out/<object dir>` exactly as
    `onepose render` does. With `reuse`, a folder that already has its render.json is kept as it is.

    Returns (object folder, render seconds or None where reused) per object; `log` gets one line per render.
    """
    log = log or (lambda line: print(line, flush=True))
    done = []
    for obj in objects:
        obj_dir = Path(out) / obj.dir_name
        if reuse and (obj_dir / "render.json").is_file():
            done.append((obj_dir, None))
            continue
        t0 = time.perf_counter()
        bundled.render(obj, obj_dir)
        seconds = time.perf_counter() - t0
        log(f"rendered {obj.dir_name} ({obj.split} object) into {obj_dir} in {seconds:.1f} s")
        done.append((obj_dir, seconds))
    return done


def make_matchers(model, thresholds: Sequence[float] = (), sift: bool = True) -> dict[str, Matcher]:
    """{"loftr": the checkpoint's threshold} or {"loftr@<thr>": ...} per coarse threshold, then "sift"."""
    matchers = {}
    for thr in thresholds or (None,):
        matchers["loftr" if thr is None else f"loftr@{thr:g}"] = loftr_matcher(model, thr)
    if sift:
        matchers["sift"] = sift_matcher()
    return matchers


def pair_sets(captures: Sequence[str | Path], *, rendered: int = 100, homography: int = 30, stereo: bool = True,
              seed: int = 1, size: int = 192) -> dict[str, list]:
    """The non-empty pair sets of the protocol: "rendered" (`heldout_pairs` of `captures`, 10-40 degrees),
    "homography" (`homography_eval_pairs` of the held-out photographs), "stereo" (`stereo_pairs`); each set
    is fixed by `seed` and `size` (a positive multiple of 8)."""
    sets = {}
    if captures and rendered:
        sets["rendered"] = mq.heldout_pairs(list(captures), rendered, seed, size=size)
    if homography:
        sets["homography"] = mq.homography_eval_pairs(homography, seed, size=size)
    if stereo:
        sets["stereo"] = mq.stereo_pairs()
    return sets


def draw_first_pairs(matchers: Mapping[str, Matcher], pairs: Sequence,
                     path_for: Callable[[str, str], str | Path]) -> list[Path]:
    """Each matcher's matches on the first pair of every object among `pairs` (green = under 3 px, red =
    wrong), written as PNG to `path_for(matcher name, object folder name)`; returns the paths written."""
    from onepose_jax.eval.pictures import write_png

    first = {}
    for pair in pairs:
        first.setdefault(mq.object_of({"name": pair.name}), pair)  # a data.pair.Pair
    written = []
    for name, match in matchers.items():
        for obj, pair in sorted(first.items(), key=lambda item: item[0]):
            k0, k1, _ = match(pair.image0, pair.image1)
            path = Path(path_for(name, obj))
            write_png(path, mq.draw_pair_matches(pair, k0, k1))
            written.append(path)
    return written


@dataclass
class MatchEval:
    """What `run_match_eval` returns: the report (`evaluate_matchers`' dict plus "breakdown"), the pictures
    written, and `seconds` spent matching and scoring."""

    report: dict
    pictures: list[Path] = field(default_factory=list)
    seconds: float = 0.0

    def table(self) -> str:
        """Every matcher x pair set (and rendered object / texture class): `onepose evaluate`'s table."""
        return results_table(self.report)

    def summary(self, set_name: str = "rendered") -> str:
        """One line per matcher on one pair set."""
        return summary_table(self.report, set_name)


def run_match_eval(captures: Sequence[str | Path], matchers: Mapping[str, Matcher],
                   sets: Mapping[str, Sequence],
                   pictures: Callable[[str, str], str | Path] | None = None) -> MatchEval:
    """Every matcher on the same pairs; rendered pairs broken down per object and texture class of `captures`
    (their render.json); with `pictures` (see `draw_first_pairs`), the first rendered pair of each object drawn.

    The report is {"protocol", "results": {matcher: {set: figures}}, "per_pair": {matcher: {set: [records]}},
    "breakdown": {matcher: {"objects": {...}, "classes": {...}}}} (empty breakdown without rendered pairs).
    """
    t0 = time.perf_counter()
    report = mq.evaluate_matchers(matchers, sets)
    report["breakdown"] = {}
    if "rendered" in sets:
        classes = mq.texture_classes(captures)
        report["breakdown"] = {m: mq.breakdown(per_set["rendered"], classes)
                               for m, per_set in report["per_pair"].items()}
    seconds = time.perf_counter() - t0
    drawn = draw_first_pairs(matchers, sets.get("rendered", ()), pictures) if pictures is not None else []
    return MatchEval(report, drawn, seconds)


# ------------------------------------------------------------------------------------------------ tables

HEADER = (f"{'pairs':>5} {'precision':>9} {'pooled':>7} {'at 1px':>7} {'matches':>8} {'AUC@5':>6} {'AUC@10':>6} "
          f"{'AUC@20':>6}")


def _fmt(figures: Mapping) -> str:
    aucs = " ".join(f"{figures[k]:>6.3f}" if k in figures else f"{'-':>6}" for k in ("auc@5", "auc@10", "auc@20"))
    return (f"{figures['n_pairs']:>5} {figures['precision']:>9.3f} {figures['precision_pooled']:>7.3f} "
            f"{figures['precision_strict']:>7.3f} {figures['matches_per_pair']:>8.1f} {aucs}")


def results_table(report: Mapping) -> str:
    """One row per matcher and pair set, then per rendered texture class and object."""
    width = max((len(m) for m in report["results"]), default=5) + 2
    lines = [f"{'matcher':<{width}} {'set':<36} {HEADER}"]
    for m, per_set in report["results"].items():
        for set_name, fig in per_set.items():
            lines.append(f"{m:<{width}} {set_name:<36} {_fmt(fig)}")
    for m, b in report.get("breakdown", {}).items():
        for group in ("classes", "objects"):
            for name, fig in b[group].items():
                lines.append(f"{m:<{width}} {'rendered/' + name:<36} {_fmt(fig)}")
    return "\n".join(lines)


def summary_table(report: Mapping, set_name: str = "rendered") -> str:
    """precision@3px, matches per pair and pose AUC@5/10/20 of each matcher on one pair set."""
    lines = [f"{'matcher':<8} {'precision@3px':>14} {'matches/pair':>13} {'AUC@5':>7} {'AUC@10':>7} {'AUC@20':>7}"]
    for name, per_set in report["results"].items():
        f = per_set[set_name]
        aucs = " ".join(f"{f.get(k, float('nan')):>7.3f}" for k in ("auc@5", "auc@10", "auc@20"))
        lines.append(f"{name:<8} {f['precision']:>14.3f} {f['matches_per_pair']:>13.1f} {aucs}")
    return "\n".join(lines)
