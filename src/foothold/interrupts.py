"""Ctrl-C and SIGTERM that stop a run even where Python drops them.

Python runs a signal's handler in the main thread between two bytecodes, wherever that thread
is. When that is inside a garbage-collector callback (JAX keeps one that runs at every
collection, ``jax._src.lib._xla_gc_callback``), a ``__del__`` or a weakref callback, the
exception the handler raises is printed as "Exception ignored in ..." and dropped, and the run
goes on to its end as if no key had been pressed: 6 of 30 Ctrl-C sent to quick sweeps at random
times in their first 3.5 s (docs/design/collect.md, "Ctrl-C and SIGTERM"). The handlers that
:func:`handling` installs remember the stop they raised; :func:`check`, which the long loops
call (shard by shard, engine call by engine call, walk step by walk step), raises it again, and
:func:`wait` waits for futures the same way. ``foothold.cli`` checks once more when the command
has returned, so that a stop always ends in its exit code (130 or 143), which a shell loop or a
job scheduler reads, even where the work finished meanwhile.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from concurrent import futures as _futures
from typing import Iterable, Iterator

POLL_S = 0.2  # how often a wait of :func:`wait` looks for a stop that was dropped


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that a run stops the way Ctrl-C stops it."""


_STOP: list[type[BaseException]] = []  # the stop a handler raised while :func:`handling` was on


def _raiser(stop: type[BaseException]):
    def handler(signum, frame):
        if not _STOP:
            _STOP.append(stop)
        raise stop()

    return handler


@contextlib.contextmanager
def handling() -> Iterator[None]:
    """For the block, SIGTERM raises :class:`Terminated` and Ctrl-C ``KeyboardInterrupt``, and
    each is remembered for :func:`check`. A SIGINT that is not Python's default (ignored, as in
    a background job, or an embedding program's own handler) is left as it is. Outside the main
    thread this does nothing. On leaving, the old handlers are back and nothing is remembered."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, _raiser(KeyboardInterrupt))
    previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, _raiser(Terminated))
    hook = sys.unraisablehook
    sys.unraisablehook = _quiet(hook)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        sys.unraisablehook = hook
        _STOP.clear()


def _quiet(hook):
    """``sys.unraisablehook`` that leaves out the stop a handler raised and Python dropped (it is
    remembered, and its traceback would only bury the command's one line); the rest goes to
    ``hook``."""

    def unraisable(info):
        if not (_STOP and isinstance(info.exc_value, (KeyboardInterrupt, Terminated))):
            hook(info)

    return unraisable


def check() -> None:
    """Raises, in the main thread, the stop that a handler of :func:`handling` raised (again, if
    it was dropped); elsewhere, or with none, returns."""
    if _STOP and threading.current_thread() is threading.main_thread():
        raise _STOP[0]()


def wait(pending: Iterable[_futures.Future]) -> None:
    """Waits for every future, raising the first one's error as soon as it fails, and a stop
    (:func:`check`) within :data:`POLL_S` of its signal even where the signal's own exception
    was dropped."""
    pending = set(pending)
    while pending:
        done, pending = _futures.wait(pending, timeout=POLL_S, return_when=_futures.FIRST_EXCEPTION)
        for future in done:
            future.result()
        check()


def result(future: _futures.Future):
    """``future.result()``, waiting as :func:`wait` does."""
    wait([future])
    return future.result()
