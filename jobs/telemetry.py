"""Job metrics shared across processes: the work-horses record, the API exports.

A job runs in a forked work-horse, so its metrics cannot live in the API's
Prometheus registry.  They are kept in Redis instead, as cumulative counters
(a histogram is its bucket counts, sum and count), written with one pipeline
per job and read by the API's collector at scrape time (``service.metrics``):

* ``hks:metrics:stage_seconds`` -- hash ``<stage>|<bucket>`` -> count of jobs whose
  stage took at most ``bucket`` seconds (``+Inf`` included), ``<stage>|sum``,
  ``<stage>|count``;
* ``hks:metrics:job_failures`` -- hash reason (error code) -> failed attempts (retried
  ones included);
* ``hks:metrics:job_outcomes`` -- hash final status -> count.

Recording never fails a job: a Redis error is logged and dropped.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

from redis import Redis

from .keys import PREFIX

log = logging.getLogger(__name__)

STAGE_SECONDS = f"{PREFIX}:metrics:stage_seconds"
JOB_FAILURES = f"{PREFIX}:metrics:job_failures"
JOB_OUTCOMES = f"{PREFIX}:metrics:job_outcomes"

#: histogram buckets of one stage's duration (s): 10 ms .. 30 min
STAGE_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1800)


def _bucket_name(b: float) -> str:
    return "+Inf" if math.isinf(b) else repr(float(b))


def record_stages(redis: Redis, durations: dict[str, float]) -> None:
    """Add one job's stage durations to the histograms."""
    if not durations:
        return
    try:
        pipe = redis.pipeline(transaction=False)
        for stage, seconds in durations.items():
            for b in (*STAGE_BUCKETS, math.inf):
                if seconds <= b:
                    pipe.hincrby(STAGE_SECONDS, f"{stage}|{_bucket_name(b)}", 1)
            pipe.hincrbyfloat(STAGE_SECONDS, f"{stage}|sum", float(seconds))
            pipe.hincrby(STAGE_SECONDS, f"{stage}|count", 1)
        pipe.execute()
    except Exception as e:  # metrics must not fail a job
        log.warning("stage metrics not recorded: %s", e)


def record_outcome(redis: Redis, status: str | None, reason: str | None = None) -> None:
    """Count a job's final ``status`` (None: not final, a retried attempt) and, for a
    failed attempt, its ``reason`` (the error code)."""
    try:
        pipe = redis.pipeline(transaction=False)
        if status is not None:
            pipe.hincrby(JOB_OUTCOMES, status, 1)
        if reason is not None:
            pipe.hincrby(JOB_FAILURES, reason, 1)
        pipe.execute()
    except Exception as e:
        log.warning("job outcome not recorded: %s", e)


@dataclass
class StageHistogram:
    buckets: list[tuple[str, float]] = field(default_factory=list)  # (le, cumulative count)
    sum: float = 0.0
    count: float = 0.0


@dataclass
class JobMetrics:
    stages: dict[str, StageHistogram]
    failures: dict[str, float]
    outcomes: dict[str, float]


def read(redis: Redis) -> JobMetrics:
    """Everything recorded so far (for the exporter)."""
    pipe = redis.pipeline(transaction=False)
    pipe.hgetall(STAGE_SECONDS)
    pipe.hgetall(JOB_FAILURES)
    pipe.hgetall(JOB_OUTCOMES)
    raw_stages, raw_failures, raw_outcomes = pipe.execute()

    def text(v: bytes | str) -> str:
        return v.decode() if isinstance(v, bytes) else v

    stages: dict[str, StageHistogram] = {}
    for k, v in raw_stages.items():
        stage, _, part = text(k).rpartition("|")
        h = stages.setdefault(stage, StageHistogram())
        if part == "sum":
            h.sum = float(text(v))
        elif part == "count":
            h.count = float(text(v))
        else:
            h.buckets.append((part, float(text(v))))
    order = {_bucket_name(b): i for i, b in enumerate((*STAGE_BUCKETS, math.inf))}
    for h in stages.values():
        have = dict(h.buckets)
        # every bucket, cumulative, in order (a missing one has the count below it)
        filled, running = [], 0.0
        for name in order:
            running = max(running, have.get(name, 0.0))
            filled.append((name, running))
        h.buckets = filled
    return JobMetrics(
        stages=stages,
        failures={text(k): float(text(v)) for k, v in raw_failures.items()},
        outcomes={text(k): float(text(v)) for k, v in raw_outcomes.items()},
    )


class StageClock:
    """Wall time of each reported stage: ``enter(stage)`` at each boundary,
    ``durations()`` at the end (the current stage closed then)."""

    def __init__(self) -> None:
        self._durations: dict[str, float] = {}
        self._stage: str | None = None
        self._since = time.perf_counter()

    def enter(self, stage: str) -> None:
        if stage == self._stage:
            return
        now = time.perf_counter()
        if self._stage is not None:
            self._durations[self._stage] = self._durations.get(self._stage, 0.0) + (
                now - self._since
            )
        self._stage, self._since = stage, now

    def durations(self) -> dict[str, float]:
        if self._stage is not None:
            self.enter("")  # closes the current stage
            self._durations.pop("", None)
            self._stage = None
        return dict(self._durations)
