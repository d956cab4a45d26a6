"""The one stop-on-signals of a process (nodes.stop.Stop)."""

from __future__ import annotations

import os
import signal

import pytest

from canflock.nodes.stop import Stop


def test_a_signal_sets_it_and_the_old_handlers_come_back() -> None:
    before = signal.getsignal(signal.SIGTERM)
    stop = Stop()
    with stop.installed():
        assert not stop()
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop() and stop.wait(0) and stop.count == 1
    assert signal.getsignal(signal.SIGTERM) is before


def test_interruptible_leaves_a_blocking_call_at_once() -> None:
    stop = Stop()
    with stop.installed():
        with pytest.raises(KeyboardInterrupt), stop.interruptible():
            os.kill(os.getpid(), signal.SIGINT)
            stop.wait(5.0)  # never reached for long: the signal raises
        assert stop() and not stop.interrupt
        with pytest.raises(KeyboardInterrupt), stop.interruptible():  # already stopped
            pass


def test_escalate_a_second_signal_means_now_and_notice_says_the_first() -> None:
    said: list[str] = []
    stop = Stop((signal.SIGINT,), escalate=True, notice=lambda: said.append("stopping"))
    with stop.installed():
        os.kill(os.getpid(), signal.SIGINT)
        assert stop() and said == ["stopping"]
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert said == ["stopping"] and stop.count == 2


def test_set_is_a_stop_without_a_signal() -> None:
    stop = Stop()
    stop.set()
    assert stop() and stop.count == 0
