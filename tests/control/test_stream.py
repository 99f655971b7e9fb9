"""ReferenceStream's own figures and timing with a stand-in for the client (it only
counts what it is given, or refuses after a while like a server that stopped the robot)
and a fake clock."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from marmctl.control.stream import Reference, ReferenceStream, stream_stats
from marmctl.errors import SafetyStop
from marmctl.protocol.messages import RefFlag, SafetyCause
from marmctl.testing import scheduling_stall


class _FakeClient:
    period_s = 0.004

    def __init__(self) -> None:
        self.sent = 0
        self.flags: list[RefFlag] = []

    def feed_motors(self, refs: Any, flag: Any) -> None:
        self.sent += 1
        self.flags.append(flag)


class _FakeTime:
    def __init__(self) -> None:
        self.now = 100.0

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.now += seconds


def test_stream_keeps_absolute_deadlines_and_catches_up_gradually() -> None:
    client = _FakeClient()
    fake = _FakeTime()
    stream = ReferenceStream(client, realtime=False, clock=fake.clock,  # type: ignore[arg-type]
                             sleep=fake.sleep)
    with stream:
        for k in range(200):
            stream.send(np.zeros(0))
            fake.now += 0.0005  # the work of one period
            if k == 100:
                fake.now += 0.040  # the machine holds the loop up for 40 ms
            stream.wait()
    stats = stream.stats()
    assert stats.sent == client.sent == 200
    sent = np.asarray(stream._sent)
    gaps = np.diff(sent)
    assert gaps.max() == pytest.approx(0.0405)
    # after the hold-up: never closer than 2.2 ms (55 % of 4 ms), then back on the grid
    assert gaps[101:].min() >= 0.0022 - 1e-12
    assert gaps[-20:] == pytest.approx(np.full(20, 0.004))
    assert sent[-1] - sent[0] == pytest.approx(199 * 0.004, abs=1e-9)  # long-run rate kept
    assert stats.late > 0 and stats.overruns == 0
    assert stats.rolling_min_hz > 225 and stats.rolling_max_hz < 500 and stats.within()
    # a hold-up longer than max_lag_periods (25 x 4 ms): the missed ticks are skipped
    with stream:
        stream.send(np.zeros(0))
        fake.now += 0.5
        stream.wait()
    assert stream.overruns >= 100


class _StoppingClient(_FakeClient):
    """Refuses every reference after ``stop_after`` (the server stopped the robot)."""

    def __init__(self, stop_after: int) -> None:
        super().__init__()
        self.stop_after = stop_after

    def feed_motors(self, refs: Any, flag: Any) -> None:
        if self.sent >= self.stop_after:
            raise SafetyStop("communication break", SafetyCause.COMM_BREAK)
        super().feed_motors(refs, flag)


def test_a_hold_up_that_made_the_server_stop_shows_in_the_figures() -> None:
    """The process is held up 50 ms right after a reference; the server stops the robot
    meanwhile and the next try is refused: the gap up to that try is the stream's."""
    client = _StoppingClient(stop_after=50)
    fake = _FakeTime()
    stream = ReferenceStream(client, realtime=False, clock=fake.clock,  # type: ignore[arg-type]
                             sleep=fake.sleep)
    with stream, pytest.raises(SafetyStop):
        for k in range(100):
            stream.send(np.zeros(0))
            if k == 49:
                fake.now += 0.050
            stream.wait()
    stats = stream.stats()
    assert stats.sent == 50
    assert stats.max_gap_s == pytest.approx(0.050, abs=1e-9)
    report = SimpleNamespace(ok=False, stream=stats)
    assert scheduling_stall(report) == "the test process was held up 50 ms between two " \
        "references"


def test_at_2_ms_the_stream_never_bursts() -> None:
    client = _FakeClient()
    client.period_s = 0.002
    fake = _FakeTime()
    stream = ReferenceStream(client, realtime=False, clock=fake.clock,  # type: ignore[arg-type]
                             sleep=fake.sleep)
    assert stream.min_interval_s == pytest.approx(0.00198)
    with stream:
        for k in range(300):
            stream.send(np.zeros(0))
            fake.now += 0.0003 + (0.010 if k == 150 else 0.0)
            stream.wait()
    gaps = np.diff(np.asarray(stream._sent))
    assert gaps.min() >= 0.00198 - 1e-12  # the server's window never sees > 505 Hz
    assert stream.stats().rolling_max_hz < 500 * 1.02


def test_control_at_2_ms_with_work_before_each_send_keeps_500_hz() -> None:
    """``control`` computes each reference (here 0.8 ms) before its send: the ticks keep
    their 2 ms grid (the spacing counted from the last send ran this loop at 360 Hz)."""
    client = _FakeClient()
    client.period_s = 0.002
    fake = _FakeTime()
    stream = ReferenceStream(client, realtime=False, clock=fake.clock,  # type: ignore[arg-type]
                             sleep=fake.sleep)

    def next_reference(t: float) -> Reference:
        fake.now += 0.0008
        return Reference(np.zeros(0), last=t >= 4.0 - 1e-9)

    with stream:
        stream.control(next_reference)
    stats = stream.stats()
    assert stats.sent == 2001 and stats.late == 0 and stats.overruns == 0
    assert np.diff(np.asarray(stream._sent)) == pytest.approx(np.full(2000, 0.002))
    assert stats.within()


def test_in_band_means_the_band_with_the_slack_the_server_allows() -> None:
    """225-500 Hz with the rate check's 2 % at either edge: a 2 ms stream catching up
    1.98 ms apart is in band, a 1.95 ms or a 4.6 ms one is not."""
    for period_s, inside in ((0.00198, True), (0.00195, False), (0.0045, True),
                             (0.0046, False)):
        stats = stream_stats(np.arange(300) * period_s, period_s)
        assert stats.within() is inside, period_s


def test_control_asks_the_application_on_the_schedule_and_ends_with_last_ref() -> None:
    client = _FakeClient()
    fake = _FakeTime()
    stream = ReferenceStream(client, realtime=False, clock=fake.clock,  # type: ignore[arg-type]
                             sleep=fake.sleep)
    asked: list[float] = []

    def next_reference(t: float) -> Reference:
        asked.append(t)
        fake.now += 0.0005 + (0.5 if len(asked) == 10 else 0.0)  # one long stall
        return Reference(np.zeros(0), last=t >= 1.0)

    again: list[float] = []

    def three_then_none(t: float) -> Reference | None:
        again.append(t)
        return None if len(again) == 3 else Reference(np.zeros(0))

    with stream:
        last = stream.control(next_reference)
        ticks = stream.ticks
        # a second call on the same stream counts its own time from 0; None sends nothing
        assert stream.control(three_then_none) is not None
    assert stream.ticks == ticks + 2
    assert again == pytest.approx([0.0, 0.004, 0.008])
    assert client.flags[-2:] == [RefFlag.MULTI_REF] * 2
    del client.flags[-2:]
    assert last is not None and last.last
    assert client.flags[-1] == RefFlag.LAST_REF
    assert client.flags[:-1] == [RefFlag.MULTI_REF] * (len(asked) - 1)
    # t is the schedule's: k * period, the skipped ticks of the stall included
    assert asked[:10] == pytest.approx([k * 0.004 for k in range(10)])
    assert asked[10] - asked[9] == pytest.approx((1 + stream.overruns) * 0.004)
    assert stream.overruns > 100 and asked[-1] >= 1.0 and asked[-2] < 1.0
