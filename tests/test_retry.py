"""The one retry helper (mpitof.retry): waits, deadline, fatal errors, stop event."""

from __future__ import annotations

import threading

import pytest

from mpitof.retry import Backoff, RetryCancelled, retry


class Clock:
    """A time source that only moves when the code under test waits."""

    def __init__(self) -> None:
        self.now = 0.0
        self.waits: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.waits.append(seconds)
        self.now += seconds


def failing(times: int, exc: BaseException, result: object = "ok"):
    calls = {"n": 0}

    def attempt() -> object:
        calls["n"] += 1
        if calls["n"] <= times:
            raise exc
        return result

    return attempt, calls


def test_returns_first_success_and_doubles_waits_up_to_the_cap():
    clock = Clock()
    attempt, calls = failing(5, OSError("gone"))
    policy = Backoff(first_s=0.1, factor=2, max_s=0.5)
    assert retry(attempt, policy, retry_on=OSError, clock=clock, sleep=clock.sleep) == "ok"
    assert calls["n"] == 6
    assert clock.waits == pytest.approx([0.1, 0.2, 0.4, 0.5, 0.5])


def test_gives_up_when_the_next_attempt_would_start_after_the_deadline():
    clock = Clock()
    error = OSError("still gone")
    attempt, calls = failing(100, error)
    policy = Backoff(first_s=0.1, factor=2, timeout_s=1.0)
    with pytest.raises(OSError) as info:
        retry(attempt, policy, retry_on=OSError, clock=clock, sleep=clock.sleep)
    assert info.value is error
    # 0.1 + 0.2 + 0.4 = 0.7 s waited; a 0.8 s wait would end after the 1 s deadline.
    assert clock.waits == pytest.approx([0.1, 0.2, 0.4])
    assert calls["n"] == 4
    assert clock.now <= 1.0


def test_a_cap_below_the_first_wait_caps_the_later_ones():
    clock = Clock()
    attempt, _ = failing(3, OSError("gone"))
    retry(attempt, Backoff(first_s=2.0, factor=2, max_s=0.5), retry_on=OSError, clock=clock, sleep=clock.sleep)
    assert clock.waits == pytest.approx([2.0, 0.5, 0.5])


def test_zero_timeout_still_tries_once():
    clock = Clock()
    attempt, calls = failing(1, OSError("x"))
    with pytest.raises(OSError):
        retry(attempt, Backoff(first_s=0.05, factor=1, timeout_s=0), retry_on=OSError, clock=clock, sleep=clock.sleep)
    assert calls["n"] == 1 and clock.waits == []


def test_fatal_subclass_and_unlisted_errors_propagate_at_once():
    class Denied(OSError):
        pass

    clock = Clock()
    attempt, calls = failing(3, Denied("permission"))
    with pytest.raises(Denied):
        retry(attempt, Backoff(0.1), retry_on=OSError, fatal=Denied, clock=clock, sleep=clock.sleep)
    attempt2, calls2 = failing(3, KeyError("bug"))
    with pytest.raises(KeyError):
        retry(attempt2, Backoff(0.1), retry_on=OSError, clock=clock, sleep=clock.sleep)
    assert calls["n"] == calls2["n"] == 1 and clock.waits == []


def test_on_retry_sees_each_failure_and_its_wait():
    clock = Clock()
    seen: list[tuple[str, float]] = []
    attempt, _ = failing(2, OSError("flaky"))
    retry(
        attempt, Backoff(0.25, factor=3), retry_on=OSError, clock=clock, sleep=clock.sleep,
        on_retry=lambda exc, delay: seen.append((str(exc), delay)),
    )
    assert seen == [("flaky", 0.25), ("flaky", 0.75)]


def test_stop_event_ends_an_endless_retry_while_it_waits():
    stop = threading.Event()
    calls = {"n": 0}

    def attempt() -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            stop.set()
        raise OSError("no device")

    with pytest.raises(RetryCancelled):
        retry(attempt, Backoff(0.001, factor=1), retry_on=OSError, stop=stop)
    assert calls["n"] == 3


def test_stop_already_set_makes_no_attempt():
    stop = threading.Event()
    stop.set()
    attempt, calls = failing(0, OSError())
    with pytest.raises(RetryCancelled):
        retry(attempt, Backoff(0.1), retry_on=OSError, stop=stop)
    assert calls["n"] == 0


@pytest.mark.parametrize(
    "kwargs",
    [dict(first_s=-1), dict(first_s=float("nan")), dict(first_s=1, factor=0.5), dict(first_s=1, max_s=0),
     dict(first_s=1, timeout_s=-1)],
)
def test_bad_policies_are_refused(kwargs):
    with pytest.raises(ValueError):
        Backoff(**kwargs)
