"""Benchmark of the command line's start-up: ``megcal --help`` and the offline overhead of ``megcal calibrate``.

Usage: ``.venv/bin/python bench/cli.py [--repeat 7]``

Each command runs as a fresh process, alternately with ``python -c pass`` so
that the machine's load falls on both alike; the figure is the best of
``--repeat`` wall times. The calibrate overhead is ``megcal calibrate`` on a
directory that does not exist: argument parsing and every import the
handler makes, up to the first byte it would read. Targets (issue 16):
``--help`` under 0.3 s, the calibrate overhead under 0.5 s.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

MEGCAL = Path(sys.executable).with_name("megcal")
COMMANDS = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "megcal --help": [str(MEGCAL), "--help"],
    "megcal calibrate (imports, no data)": [str(MEGCAL), "calibrate", "/nonexistent-session", "--out", "/dev/null"],
}
TARGETS = {"megcal --help": 0.3, "megcal calibrate (imports, no data)": 0.5}


def _wall(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    best = dict.fromkeys(COMMANDS, float("inf"))
    for _ in range(args.repeat):
        for name, command in COMMANDS.items():
            best[name] = min(best[name], _wall(command))
    base = best["python -c pass"]
    print(f"| command | wall time (best of {args.repeat}) | beyond python -c pass | target |")
    print("|---|---|---|---|")
    failed = False
    for name, seconds in best.items():
        target = TARGETS.get(name)
        ok = target is None or seconds < target
        failed |= not ok
        mark = "-" if target is None else f"< {target} s {'ok' if ok else 'MISSED'}"
        print(f"| {name} | {seconds * 1e3:.0f} ms | {(seconds - base) * 1e3:+.0f} ms | {mark} |")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
