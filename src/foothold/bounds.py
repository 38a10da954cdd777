"""Input bounds: every numeric config field and CLI flag is checked here before any work starts.

Each check raises the caller's own named error (``TerrainError``, ``EvolveError``, ...) with the
field's name in the message and in ``error.field``, so that ``foothold.cli`` can name the flag
that set it (``--refine-steps`` for ``refine_steps``). Sizes that decide how much memory a stage
allocates are checked against :func:`memory_budget` with an estimate of what the stage would ask
for, so a bad size ends in a message instead of an out-of-memory kill.
"""

from __future__ import annotations

import math
import os
from typing import Any, Mapping

import numpy as np

# A machine's memory that one stage may plan to use; the rest stays for the OS, JAX's own buffers
# and whatever else runs there.
MEMORY_SHARE = 0.5
_FALLBACK_MEMORY = 8 * 2**30  # bytes, where the OS does not say


def field_error(error: type[Exception], field: str, message: str) -> Exception:
    """``error(f"{field} {message}")`` carrying ``field`` for the CLI to name the flag."""
    exc = error(f"{field} {message}")
    exc.field = field  # type: ignore[attr-defined]
    return exc


def choose(registry: Mapping[str, Any], name: Any, *, error: type[Exception], what: str = "preset") -> Any:
    """``registry[name]``, or ``error`` naming the unknown ``what`` and the names there are."""
    if not isinstance(name, str) or name not in registry:
        raise error(f"unknown {what} {name!r}; choose one of {sorted(registry)}")
    return registry[name]


def _is_integer(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def check_int(value: Any, field: str, *, error: type[Exception], low: int | None = None,
              high: int | None = None) -> int:
    """An integer (never a bool or a float) in ``[low, high]``."""
    if not _is_integer(value):
        raise field_error(error, field, f"must be an integer, got {value!r}")
    value = int(value)
    if (low is not None and value < low) or (high is not None and value > high):
        raise field_error(error, field, f"must be in {_interval(low, high)}, got {value}")
    return value


def check_float(value: Any, field: str, *, error: type[Exception], low: float | None = None,
                high: float | None = None, low_open: bool = False, allow_inf: bool = False) -> float:
    """A real number, finite unless ``allow_inf`` (then +inf only), in ``[low, high]`` (or
    ``(low, high]`` with ``low_open``). NaN is always refused."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise field_error(error, field, f"must be a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:  # an integer beyond float64
        raise field_error(error, field, f"must be a number within float range, got an integer of "
                                        f"{len(str(value))} digits") from None
    if math.isnan(value) or (math.isinf(value) and not (allow_inf and value > 0)):
        raise field_error(error, field, f"must be {'a number or +inf' if allow_inf else 'finite'}, got {value}")
    below = low is not None and (value <= low if low_open else value < low)
    if below or (high is not None and value > high):
        raise field_error(error, field, f"must be in {_interval(low, high, low_open)}, got {value}")
    return value


def _items(value: Any, field: str, length: int | tuple[int, int], error: type[Exception],
           what: str) -> tuple:
    """``value`` as a tuple of ``length`` items (a count, or an inclusive (min, max) range)."""
    low, high = (length, length) if isinstance(length, int) else length
    count = f"{low}" if low == high else f"{low} to {high}"
    if isinstance(value, (str, bytes)):
        raise field_error(error, field, f"must be {count} {what}, got {value!r}")
    try:
        items = tuple(value)
    except TypeError:
        raise field_error(error, field, f"must be {count} {what}, got {value!r}") from None
    if not low <= len(items) <= high:
        raise field_error(error, field, f"must be {count} {what}, got {len(items)}: {value!r}")
    return items


def check_floats(value: Any, field: str, length: int | tuple[int, int], *, error: type[Exception],
                 low: float | None = None, high: float | None = None) -> tuple[float, ...]:
    """``length`` finite numbers (a count or a (min, max) range of counts), each in ``[low, high]``."""
    return tuple(check_float(v, field, error=error, low=low, high=high)
                 for v in _items(value, field, length, error, "numbers"))


def check_ints(value: Any, field: str, length: int | tuple[int, int], *, error: type[Exception],
               low: int | None = None, high: int | None = None) -> tuple[int, ...]:
    """``length`` integers (a count or a (min, max) range of counts), each in ``[low, high]``."""
    return tuple(check_int(v, field, error=error, low=low, high=high)
                 for v in _items(value, field, length, error, "integers"))


def _interval(low, high, low_open: bool = False) -> str:
    left = "(" if low_open else "["
    return f"{left}{'-inf' if low is None else low}, {'inf' if high is None else high}]"


def memory_budget() -> int:
    """Bytes a stage may plan to allocate: :data:`MEMORY_SHARE` of the machine's memory."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        total = _FALLBACK_MEMORY
    return int(MEMORY_SHARE * (total if total > 0 else _FALLBACK_MEMORY))


def check_memory(estimate_bytes: float, field: str, what: str, *, error: type[Exception]) -> None:
    """Refuses a size whose estimated allocation exceeds :func:`memory_budget`."""
    budget = memory_budget()
    if not estimate_bytes <= budget:  # also refuses NaN
        raise field_error(error, field, f"too large: {what} would need about {_bytes(estimate_bytes)}, "
                                        f"more than the {_bytes(budget)} this machine allows a stage")


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    raise AssertionError  # unreachable
