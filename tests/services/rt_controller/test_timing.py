"""The loop timer on the real CLOCK_MONOTONIC: an absolute grid, sleep then spin, overruns; tick statistics."""

from __future__ import annotations

import time

import numpy as np
import pytest

from services.rt_controller.timing import LoopStats, LoopTimer

PERIOD = 0.002


def test_wake_ups_stay_on_an_absolute_grid_so_lateness_never_accumulates():
    timer = LoopTimer(PERIOD, spin_tail_s=0.0005)
    timer.start()
    first = timer.deadline_ns
    wakes = [timer.wait() for _ in range(100)]
    # every wake-up is at or after a point of the one absolute grid (a loaded machine may skip slots,
    # then the next wake-up lands on a later point of the same grid), and the grid never drifts
    offsets = np.array(wakes) - first
    assert np.all(offsets >= 0)
    late = offsets % timer.period_ns
    assert timer.deadline_ns == first + 100 * timer.period_ns or timer.overruns > 0
    # on a quiet machine the spin tail lands within microseconds; a loaded CI box gets slack
    assert np.median(late) < 200_000
    assert timer.ticks == 100


def test_a_tick_that_runs_past_the_next_deadline_is_an_overrun_and_missed_slots_are_skipped():
    timer = LoopTimer(PERIOD, spin_tail_s=0.0005)
    timer.start()
    timer.wait()
    grid0 = timer.deadline_ns
    time.sleep(0.0071)  # this tick's work takes 7.1 ms: three more deadlines pass
    timer.wait()  # runs at once, late
    assert timer.overruns == 1 and timer.missed >= 2
    assert (timer.deadline_ns - grid0) % timer.period_ns == 0  # still on the same grid
    assert timer.deadline_ns > time.monotonic_ns() - timer.period_ns
    before = timer.overruns
    for _ in range(5):
        timer.wait()
    assert timer.overruns == before  # back on time


def test_the_timer_refuses_a_spin_tail_longer_than_the_period():
    with pytest.raises(ValueError, match="spin_tail_s"):
        LoopTimer(PERIOD, spin_tail_s=0.003)


def test_tick_statistics_are_a_ring_the_reader_pages_through():
    stats = LoopStats(size=8)
    for k in range(5):
        stats.record(2000.0 + k, 1.0, 50.0)
    cursor, periods, _, computes = stats.since(0)
    assert cursor == 5 and list(periods) == [2000, 2001, 2002, 2003, 2004] and list(computes) == [50.0] * 5
    for k in range(5, 20):
        stats.record(2000.0 + k, 1.0, 50.0)
    cursor, periods, _, _ = stats.since(cursor)  # the reader fell behind: it gets the newest it can
    assert cursor == 20 and list(periods) == [2000.0 + k for k in range(13, 20)]
    periods, _, _ = stats.window(3)
    assert list(periods) == [2017, 2018, 2019]
