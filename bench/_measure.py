"""Helpers for the benches: wall time, CPU time and peak resident memory of a block.

Peak memory is sampled from /proc/self/statm by a background thread every
10 ms, so allocations made in C (CHOLMOD, kd-trees, ARPACK) count too, which
tracemalloc would miss.  Reported as the peak above the RSS at the block's start.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE


@dataclass
class Measure:
    seconds: float = 0.0
    #: CPU seconds of the whole process (all its threads) during the block
    cpu_seconds: float = 0.0
    peak_bytes: int = 0


@contextmanager
def measure() -> Iterator[Measure]:
    out = Measure()
    start_rss = rss_bytes()
    peak = [start_rss]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], rss_bytes())
            stop.wait(0.01)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    c0 = time.process_time()
    try:
        yield out
    finally:
        out.seconds = time.perf_counter() - t0
        out.cpu_seconds = time.process_time() - c0
        stop.set()
        th.join()
        out.peak_bytes = max(peak[0], rss_bytes()) - start_rss
