"""drivers.cli.StopRequest: SIGINT and SIGTERM as a request the loops honour at safe points."""

from __future__ import annotations

import os
import signal

import pytest

from drivers.cli import StopRequest

pytestmark = pytest.mark.usefixtures("keep_signal_handlers")


def test_a_signal_is_only_noted_until_the_loop_checks() -> None:
    stop = StopRequest()
    stop.check()
    os.kill(os.getpid(), signal.SIGTERM)  # delivered before kill returns: no exception
    assert stop.signum == signal.SIGTERM
    with pytest.raises(KeyboardInterrupt):
        stop.check()


def test_the_second_signal_lets_the_clean_up_finish_and_the_third_stops_it() -> None:
    stop = StopRequest()
    os.kill(os.getpid(), signal.SIGINT)
    os.kill(os.getpid(), signal.SIGTERM)
    assert (stop.signum, stop.count) == (signal.SIGINT, 2)
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
    assert stop.count == StopRequest.FORCE_AT


def test_an_ignored_sigint_stays_ignored() -> None:
    """A background job of a shell without job control starts with SIGINT ignored."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop = StopRequest()
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    os.kill(os.getpid(), signal.SIGINT)
    stop.check()
    assert stop.signum is None
