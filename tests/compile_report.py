"""Opt-in pytest plugin: where a test's time goes in XLA compilation (docs/benchmarks.md, "Test-suite time").

    python -m pytest -q -n 2 -p tests.compile_report tests
    python -m tests.compile_report            # summarise the JSON lines written by the run above

Each test appends one JSON line to $COMPILE_REPORT (default .pytest_cache/compile_report.jsonl): its wall time,
worker, and every program it compiled (name, seconds) or read from the persistent compilation cache. The summary
lists the tests with the most compile time, the programs compiled most often, and how much time went to small
programs (under 0.5 s: usually one eager operation each, which a jitted call would fold into one compile).
It switches on `jax_log_compiles`, which logs every compile through the `jax` logger.
"""

from __future__ import annotations

import json
import logging
import os
import re
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

_DEFAULT = Path(__file__).resolve().parents[1] / ".pytest_cache" / "compile_report.jsonl"
_FINISHED = re.compile(r"Finished XLA compilation of (\S+) in ([0-9.e+-]+) sec")
_HIT = re.compile(r"Persistent compilation cache hit for '([^']+)'")
SMALL_S = 0.5


class _Collector(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.events: list[tuple[str, float, bool]] = []  # (program, seconds, from the persistent cache)

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if m := _FINISHED.search(message):
            self.events.append((m.group(1), float(m.group(2)), False))
        elif m := _HIT.search(message):
            self.events.append((m.group(1), 0.0, True))


_collector = _Collector()


def pytest_configure(config):
    import jax

    jax.config.update("jax_log_compiles", True)
    logger = logging.getLogger("jax")
    logger.addHandler(_collector)
    logger.setLevel(logging.DEBUG)
    logger.propagate = False  # the compile log goes to the report, not to each test's captured output


def _report_path() -> Path:
    return Path(os.environ.get("COMPILE_REPORT", _DEFAULT))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _collector.events.clear()
    start = time.perf_counter()
    yield
    row = {"test": item.nodeid, "wall_s": round(time.perf_counter() - start, 2),
           "worker": os.environ.get("PYTEST_XDIST_WORKER", "main"),
           "compiles": [[name, round(s, 3)] for name, s, hit in _collector.events if not hit],
           "cache_hits": [name for name, _, hit in _collector.events if hit]}
    path = _report_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:  # one short line per test: appends from the workers do not interleave
        f.write(json.dumps(row) + "\n")


def summarise(rows: list[dict], top: int = 25) -> str:
    """The report's text: totals, the tests with most compile time, the most compiled programs."""
    compile_s = {r["test"]: sum(s for _, s in r["compiles"]) for r in rows}
    small = [(r["test"], s) for r in rows for _, s in r["compiles"] if s < SMALL_S]
    lines = [f"{len(rows)} tests, {sum(r['wall_s'] for r in rows):.0f} s of test time, "
             f"{sum(compile_s.values()):.0f} s compiling ({sum(len(r['compiles']) for r in rows)} programs, "
             f"{len(small)} under {SMALL_S} s taking {sum(s for _, s in small):.0f} s), "
             f"{sum(len(r['cache_hits']) for r in rows)} persistent-cache hits", "",
             "test wall s | compile s | programs | test"]
    for r in sorted(rows, key=lambda r: -compile_s[r["test"]])[:top]:
        lines.append(f"{r['wall_s']:10.1f} | {compile_s[r['test']]:9.1f} | {len(r['compiles']):8d} | {r['test']}")
    per_name, count = Counter(), Counter()
    for r in rows:
        for name, s in r["compiles"]:
            per_name[name] += s
            count[name] += 1
    lines += ["", "compile s | times | program"]
    lines += [f"{s:9.1f} | {count[name]:5d} | {name}" for name, s in per_name.most_common(top)]
    return "\n".join(lines)


if __name__ == "__main__":
    source = Path(sys.argv[1]) if len(sys.argv) > 1 else _report_path()
    print(summarise([json.loads(line) for line in source.read_text().splitlines() if line.strip()]))
