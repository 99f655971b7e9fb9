"""The one place for realtime tuning: everything it changes is undone."""

from __future__ import annotations

import gc
import os
import sys

from marmctl.control.realtime import realtime_scope, streaming_tuning


def _policy() -> int | None:
    getter = getattr(os, "sched_getscheduler", None)
    return None if getter is None else getter(0)


def test_streaming_tuning_is_undone() -> None:
    gc.unfreeze()  # (the suite's conftest freezes the heap before each module)
    switch, threshold, policy = sys.getswitchinterval(), gc.get_threshold(), _policy()
    with streaming_tuning(full_collections=False) as fifo:
        assert sys.getswitchinterval() <= 0.0005
        assert gc.get_freeze_count() > 0
        assert gc.get_threshold()[2] > threshold[2]
        assert isinstance(fifo, bool)
    assert sys.getswitchinterval() == switch
    assert gc.get_threshold() == threshold
    assert gc.get_freeze_count() == 0
    assert _policy() == policy


def test_full_collections_stay_by_default_and_the_policy_comes_back() -> None:
    threshold, policy = gc.get_threshold(), _policy()
    with streaming_tuning():
        assert gc.get_threshold() == threshold
    with realtime_scope():
        pass
    assert _policy() == policy


def test_a_heap_frozen_before_the_stream_stays_frozen() -> None:
    gc.freeze()  # the process's own choice (a server after start, this suite)
    before = gc.get_freeze_count()
    assert before > 0
    with streaming_tuning():
        pass
    assert gc.get_freeze_count() >= before
