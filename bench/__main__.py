"""Run every benchmark module (`bench/bench_*.py` with a ``run(results)`` function).

Each module prints its own figures and adds them to one dict, written to
``.bench/results.json``. Benchmarks measure; they never assert (these machines are
shared and noisy). ``python -m bench NAME…`` runs only the named modules
(``python -m bench master link``).
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from bench import RESULTS_PATH, write_results


def _modules(selected: list[str]) -> list[str]:
    here = Path(__file__).parent
    names = sorted(
        m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_")
    )
    if selected:
        wanted = {f"bench_{s.removeprefix('bench_')}" for s in selected}
        unknown = wanted - set(names)
        if unknown:
            raise SystemExit(f"unknown benchmark(s): {', '.join(sorted(unknown))}; have {names}")
        names = [n for n in names if n in wanted]
    return names


def main(argv: list[str]) -> int:
    results: dict[str, Any] = {}
    failed: list[str] = []
    for name in _modules(argv):
        print(f"== {name} ==", flush=True)
        started = time.monotonic()
        try:
            module = importlib.import_module(f"bench.{name}")
            module.run(results)
        except Exception:  # a broken benchmark must not hide the others' figures
            traceback.print_exc()
            failed.append(name)
        print(f"   ({time.monotonic() - started:.1f} s)", flush=True)
    write_results(results)  # figures of modules not run this time are kept
    print(f"figures written to {RESULTS_PATH}")
    if failed:
        print(f"benchmarks that failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
