"""Independent solves on several cores: the tracker's candidate starts (track.Tracker.step)
and the global fit's per-frame passes (fit._Sequence.evaluate).

Threads, not processes: every kernel the solves spend their time in is `nogil=True`, so
the threads run them at once while sharing the model's tables.  The results do not depend
on the number of threads: each task is computed as it would be alone, and the caller
combines them in the order of `items` (tests/solver/test_parallel.py).

The number of threads: `set_threads(n)`, else the environment variable
METABALL_MOCAP_THREADS, else the cores this process may run on.  1 runs everything in the
calling thread.
"""

import os
import warnings
from collections import deque
from concurrent.futures import ThreadPoolExecutor

ENV = "METABALL_MOCAP_THREADS"
_threads = None
_pools = {}


def set_threads(n):
    """Use `n` threads from now on (None: back to the environment / the core count)."""
    global _threads
    _threads = None if n is None else max(1, int(n))


def threads():
    """The number of threads `map_ordered` uses."""
    if _threads is not None:
        return _threads
    value = os.environ.get(ENV, "").strip()
    if value:
        try:
            return max(1, int(value))
        except ValueError:
            warnings.warn(f"{ENV}={value!r} is not a number of threads; using every core", stacklevel=2)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _pool(n):
    if n not in _pools:
        _pools[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="metaball_mocap")
    return _pools[n]


def map_ordered(fn, items):
    """[fn(item) for item in items], the calls spread over threads(); an exception of any
    call is raised here (the first in the order of `items`)."""
    return list(imap_ordered(fn, items))


def imap_ordered(fn, items):
    """fn(item) for item in items, yielded in that order, the calls spread over threads()
    with at most twice that many results waiting (a long sequence's per-frame results are
    never all held at once)."""
    items = list(items)
    n = min(threads(), len(items))
    if n <= 1:
        for item in items:
            yield fn(item)
        return
    pool, pending, nxt = _pool(n), deque(), 0
    try:
        while pending or nxt < len(items):
            while nxt < len(items) and len(pending) < 2 * n:
                pending.append(pool.submit(fn, items[nxt]))
                nxt += 1
            yield pending.popleft().result()
    finally:
        for future in pending:
            future.cancel()
