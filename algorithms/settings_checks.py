"""Checks of the settings dataclasses' fields and of the algorithms' vector inputs, with
errors that name the field.

Every settings class of :mod:`algorithms` is frozen and checked once, in ``__post_init__``: a
value that is not finite or is out of range would otherwise surface later as a wrong motion
(a negative speed cap moves the actuator *away* from its placement; a NaN height limit turns
its penalty off, since ``max(0.0, nan)`` is 0), not as an error.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from numbers import Integral, Real

import numpy as np
from numpy.typing import NDArray


def _value(settings: object, name: str) -> object:
    return getattr(settings, name)


def _real(settings: object, name: str) -> float | None:
    """The field as a float if it is a finite real number, else None."""
    raw = _value(settings, name)
    if not is_real_number(raw):
        return None
    value = float(raw)  # type: ignore[arg-type]
    return value if math.isfinite(value) else None


def is_real_number(value: object) -> bool:
    """Whether ``value`` is a real number (numpy scalars included), bool excluded.

    bool is an Integral, so True would otherwise pass as 1.0.
    """
    return isinstance(value, Real) and not isinstance(value, bool)


def is_integer(value: object) -> bool:
    """Whether ``value`` is an integer (numpy integers included), bool excluded."""
    return isinstance(value, Integral) and not isinstance(value, bool)


def check_fields(
    settings: object,
    positive: Iterable[str] = (),
    non_negative: Iterable[str] = (),
    finite: Iterable[str] = (),
    integers: Mapping[str, int] | None = None,
) -> None:
    """Raise ValueError naming the first field of ``settings`` that is out of its range.

    Parameters
    ----------
    settings : object
        A settings dataclass instance; errors read "ClassName.field: expected ...".
    positive : iterable of str
        Fields that must be finite real numbers > 0.
    non_negative : iterable of str
        Fields that must be finite real numbers >= 0.
    finite : iterable of str
        Fields that must be finite real numbers (any sign).
    integers : mapping of str to int, optional
        Fields that must be integers (not bool), each at least its mapped minimum.

    Raises
    ------
    ValueError
        For the first field that fails, with its name and value.
    """
    owner = type(settings).__name__
    for name in positive:
        value = _real(settings, name)
        if value is None or not value > 0:
            raise ValueError(
                f"{owner}.{name}: expected a positive number, got {_value(settings, name)!r}"
            )
    for name in non_negative:
        value = _real(settings, name)
        if value is None or not value >= 0:
            raise ValueError(
                f"{owner}.{name}: expected a number >= 0, got {_value(settings, name)!r}"
            )
    for name in finite:
        if _real(settings, name) is None:
            raise ValueError(
                f"{owner}.{name}: expected a finite number, got {_value(settings, name)!r}"
            )
    for name, least in (integers or {}).items():
        raw = _value(settings, name)
        if not (is_integer(raw) and int(raw) >= least):  # type: ignore[call-overload]
            raise ValueError(f"{owner}.{name}: expected an integer >= {least}, got {raw!r}")


def finite_vector3(value: object, name: str) -> NDArray[np.float64]:
    """``value`` as a float array of shape (3,).

    Raises
    ------
    ValueError
        ``"<name>: expected 3 finite numbers, got <value>"`` for anything else (another
        shape, a NaN or an infinity, something that is not numbers at all).
    """
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        array = np.full(1, np.nan)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: expected 3 finite numbers, got {value!r}")
    return array
