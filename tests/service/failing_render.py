"""A figure that cannot be drawn, for the render processes' tests.

A module of its own, importing nothing heavy: a render process imports it
to unpickle the function, and a test module's imports (mne, httpx) would
make that child compete for the CPU with the loop whose latency is measured.
"""

from __future__ import annotations

import os
import time


def failing_render(calls: str) -> bytes:
    """Note the process that tried in the file ``calls``, take a second, then fail."""
    with open(calls, "a") as f:
        f.write(f"{os.getpid()}\n")
    time.sleep(1.0)
    raise ValueError("a figure that cannot be drawn")
