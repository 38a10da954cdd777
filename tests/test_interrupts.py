"""Ctrl-C and SIGTERM that Python drops inside a callback still stop the run (foothold.interrupts)."""

from __future__ import annotations

import gc
import signal
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from foothold import interrupts

STOPS = [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, interrupts.Terminated)]


def _signal_inside_a_gc_callback(signum, monkeypatch) -> list:
    """Sends ``signum`` from a garbage-collector callback, which then runs on (as JAX's does) so
    that the handler runs inside it; returns the exceptions that Python dropped there."""
    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: dropped.append(info.exc_type))

    def callback(phase, info):
        if phase == "start":
            signal.raise_signal(signum)
            for _ in range(1000):  # bytecodes: the pending handler runs here, inside the callback
                pass

    gc.callbacks.append(callback)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(callback)
    return dropped


@pytest.mark.parametrize("signum, stop", STOPS)
def test_a_stop_dropped_inside_a_gc_callback_is_raised_at_the_next_check(python_sigint, monkeypatch, signum,
                                                                          stop):
    before = signal.getsignal(signum)
    with interrupts.handling():
        dropped = _signal_inside_a_gc_callback(signum, monkeypatch)
        assert dropped == [stop]  # what Python does with it: printed and gone
        with pytest.raises(stop):
            interrupts.check()
        with pytest.raises(stop):  # and again, until the command has ended
            interrupts.check()
    interrupts.check()  # nothing remembered once the block is left
    assert signal.getsignal(signum) is before


def test_check_raises_only_in_the_main_thread(python_sigint, monkeypatch):
    with interrupts.handling():
        _signal_inside_a_gc_callback(signal.SIGINT, monkeypatch)
        with ThreadPoolExecutor(1) as pool:
            pool.submit(interrupts.check).result()  # a worker thread goes on
        with pytest.raises(KeyboardInterrupt):
            interrupts.check()


def test_an_ignored_sigint_stays_ignored():
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with interrupts.handling():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    finally:
        signal.signal(signal.SIGINT, before)


def test_wait_raises_a_dropped_stop_while_the_futures_run(python_sigint, monkeypatch):
    release = threading.Event()
    with interrupts.handling(), ThreadPoolExecutor(1) as pool:
        future = pool.submit(release.wait, 60)
        try:
            _signal_inside_a_gc_callback(signal.SIGINT, monkeypatch)
            with pytest.raises(KeyboardInterrupt):
                interrupts.wait([future])
            assert not future.done()  # it did not wait for the work
        finally:
            release.set()


def test_wait_raises_a_worker_error_before_the_others_finish():
    release = threading.Event()
    with ThreadPoolExecutor(2) as pool:
        slow = pool.submit(release.wait, 60)
        failing = pool.submit(lambda: 1 / 0)
        try:
            with pytest.raises(ZeroDivisionError):
                interrupts.wait([slow, failing])
            assert not slow.done()
        finally:
            release.set()
        assert interrupts.result(pool.submit(lambda: 7)) == 7
