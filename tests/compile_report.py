"""Opt-in pytest plugin: where a test's time goes in XLA compilation (docs/benchmarks.md, "Test-suite time").

    python -m pytest -q -n 2 -p tests.compile_report tests
    python -m tests.compile_report            # summarise the JSON lines written by the run above

Each test appends one JSON line to $COMPILE_REPORT (default .pytest_cache/compile_report.jsonl): its wall time,
worker, every program it compiled (name, seconds, input types) and every one it read from the persistent
compilation cache (a hit's load time is not counted as compiling). The summary lists the tests with the most
compile time, the programs compiled most often, how much time went to small programs (under 0.5 s: usually one
eager operation each, which a jitted call would fold into one compile), and the larger programs compiled more
than once for the same input types (the same network called through another function or static argument: tests
that share one call would share one compile through the cache).
It switches on `jax_log_compiles`, which logs every compile through the `jax` logger.
"""

from __future__ import annotations

import hashlib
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
_STARTED = re.compile(r"Compiling (\S+) with global shapes and types (.*?)\. Argument mapping", re.S)
SMALL_S = 0.5


class _Collector(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.events: list[tuple[str, float, bool, str]] = []  # (program, seconds, from the cache, input types)
        self._types = ""  # the input types of the compile in progress
        self._hit = False  # that compile was answered by the persistent cache

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if m := _STARTED.search(message):
            self._types, self._hit = m.group(2), False
        elif _HIT.search(message):
            self._hit = True  # logged before the compile's "Finished", whose time is then the time to load it
        elif m := _FINISHED.search(message):
            self.events.append((m.group(1), float(m.group(2)), self._hit, self._types))
            self._hit = False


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
           # each compile: program, seconds, a digest of its input types and their last 300 characters (the
           # weights come first and are the same for every input size; the inputs, and what tells them apart, last)
           "compiles": [[name, round(s, 3), hashlib.sha1(types.encode()).hexdigest()[:12], types[-300:]]
                        for name, s, hit, types in _collector.events if not hit],
           "cache_hits": [name for name, _, hit, _ in _collector.events if hit]}
    path = _report_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:  # one short line per test: appends from the workers do not interleave
        f.write(json.dumps(row) + "\n")


def summarise(rows: list[dict], top: int = 25) -> str:
    """The report's text: totals, the tests with most compile time, the most compiled programs."""
    compile_s = {r["test"]: sum(c[1] for c in r["compiles"]) for r in rows}
    small = [(r["test"], c[1]) for r in rows for c in r["compiles"] if c[1] < SMALL_S]
    lines = [f"{len(rows)} tests, {sum(r['wall_s'] for r in rows):.0f} s of test time, "
             f"{sum(compile_s.values()):.0f} s compiling ({sum(len(r['compiles']) for r in rows)} programs, "
             f"{len(small)} under {SMALL_S} s taking {sum(s for _, s in small):.0f} s), "
             f"{sum(len(r['cache_hits']) for r in rows)} persistent-cache hits", "",
             "test wall s | compile s | programs | test"]
    for r in sorted(rows, key=lambda r: -compile_s[r["test"]])[:top]:
        lines.append(f"{r['wall_s']:10.1f} | {compile_s[r['test']]:9.1f} | {len(r['compiles']):8d} | {r['test']}")
    per_name, count = Counter(), Counter()
    # (program, input-types digest) -> [(test, seconds)]: more than one entry is the same name and inputs compiled
    # again (another function or static argument of that name, or another worker before the cache held it)
    same: dict[tuple[str, str], list[tuple[str, float]]] = {}
    for r in rows:
        for name, s, *types in r["compiles"]:
            per_name[name] += s
            count[name] += 1
            if s >= SMALL_S and types:
                same.setdefault((name, types[0]), []).append((r["test"].split("::")[-1][:50], s))
    lines += ["", "compile s | times | program"]
    lines += [f"{s:9.1f} | {count[name]:5d} | {name}" for name, s in per_name.most_common(top)]
    again = sorted(((name, v) for (name, _), v in same.items() if len(v) > 1), key=lambda nv: -sum(s for _, s in nv[1]))
    lines += ["", f"programs of {SMALL_S} s or more compiled more than once for the same input types:",
              "compile s | times | program | tests"]
    lines += [f"{sum(s for _, s in v):9.1f} | {len(v):5d} | {name} | {', '.join(sorted({t for t, _ in v}))[:200]}"
              for name, v in again[:top]]
    return "\n".join(lines)


if __name__ == "__main__":
    source = Path(sys.argv[1]) if len(sys.argv) > 1 else _report_path()
    print(summarise([json.loads(line) for line in source.read_text().splitlines() if line.strip()]))
