"""Where the reports' figures are drawn: a pool of processes, and a cache of what they drew.

Room of the house: the reports room's renderer. matplotlib is not
thread-safe (its font and text caches, its rcParams are process-wide), and
drawing an SVG is Python code that holds the GIL, so threads would neither
be safe nor faster. Each figure is drawn instead in one of a few ``spawn``ed
processes (``MEGCAL_RENDER_PROCESSES``), each with its own matplotlib, so
that the four figures of a report are drawn at once, side by side, and a
request waiting for one holds no thread of the request pool.

A version is immutable, and so is the version it is compared against once
chosen, so a figure is cached under its key and drawn once per server
process; two requests for one key wait on the same drawing. A drawing that
raised is logged once and cached as a failure (answered as a 500 with a
reference after). A pool whose process died (killed, out of memory) is
replaced, and that one drawing is refused, not cached.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import threading
import uuid
from collections import OrderedDict
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

from ..exceptions import RenderFailed

CACHE_ENTRIES = 256
DEFAULT_PROCESSES = 2

log = logging.getLogger("megcal.reports")


@dataclass(frozen=True)
class _Failure:
    reference: str


class _Cache:
    """A small LRU of rendered bytes; versions are immutable, so entries never go stale."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._items: OrderedDict[tuple, bytes | _Failure] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple) -> bytes | _Failure | None:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            return None

    def put(self, key: tuple, value: bytes | _Failure) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self._size:
                self._items.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


def warm() -> None:
    """Draw a little in a new render process (matplotlib's fonts and text caches) before its first figure."""
    import io

    from matplotlib.figure import Figure

    from . import plots  # noqa: F401  (its rcParams)

    fig = Figure(figsize=(2, 2))
    ax = fig.add_subplot()
    fig.colorbar(ax.scatter([0, 1], [0, 1], c=[0, 1]), ax=ax).set_label("warm (mm)")
    ax.set_title("warm")
    fig.savefig(io.BytesIO(), format="svg")


class Renderer:
    """The process pool, the cache and the drawings in flight."""

    def __init__(self) -> None:
        self.cache = _Cache(CACHE_ENTRIES)
        self._processes = DEFAULT_PROCESSES
        self._pool: ProcessPoolExecutor | None = None
        self._inflight: dict[tuple, Future] = {}
        self._lock = threading.Lock()

    def start(self, processes: int = DEFAULT_PROCESSES, *, warm=warm, wait: bool = True) -> None:
        """Start (or restart with ``processes``) the pool and run ``warm`` in each, so the first report is not slower.

        With ``wait=False`` the processes warm in the background (a server's start-up does not wait for matplotlib).
        """
        self.stop()
        with self._lock:
            self._processes = processes
            pool = self._pool_locked()
        warming = [pool.submit(warm) for _ in range(processes)]
        if wait:
            for future in warming:
                future.result()

    def stop(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def _pool_locked(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self._processes, mp_context=multiprocessing.get_context("spawn"))
        return self._pool

    def _submit(self, key: tuple, fn, args) -> Future:
        with self._lock:
            future = self._inflight.get(key)
            if future is None:
                future = self._pool_locked().submit(fn, *args)
                self._inflight[key] = future
                future.add_done_callback(lambda f: self._done(key, f))
            return future

    def _done(self, key: tuple, future: Future) -> None:
        error = None if future.cancelled() else future.exception()
        if isinstance(error, BrokenProcessPool):
            with self._lock:
                self._pool = None  # the next drawing starts a new pool
        elif not future.cancelled():
            if error is None:
                self.cache.put(key, future.result())
            else:
                failure = _Failure(uuid.uuid4().hex[:12])
                log.error("render of %s failed (reference %s); the failure is cached", key, failure.reference, exc_info=error)
                self.cache.put(key, failure)
        with self._lock:
            self._inflight.pop(key, None)

    async def rendered(self, key: tuple, fn, *args) -> bytes:
        """``fn(*args)``'s bytes, drawn in a render process once and cached under ``key``."""
        hit = self.cache.get(key)
        if hit is None:
            future = self._submit(key, fn, args)
            try:
                await asyncio.wrap_future(future)
            except BrokenProcessPool:
                raise RenderFailed("the figure's drawing process stopped; try again") from None
            except Exception:
                pass  # cached as a failure by _done, answered below
            hit = self.cache.get(key)
            if hit is None:  # evicted already, or a failure _done has not recorded yet
                hit = future.result() if future.exception() is None else _Failure("unrecorded")
        if isinstance(hit, _Failure):
            raise RenderFailed(f"this report could not be drawn; quote reference {hit.reference} to the operator")
        return hit


renderer = Renderer()
