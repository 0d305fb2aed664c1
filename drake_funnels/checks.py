"""Input checks shared by the whole package: each names the parameter and the bad value."""

from __future__ import annotations

import json
import numbers
from pathlib import Path

import numpy as np


def is_real(value) -> bool:
    """Whether ``value`` is one real number (Python or numpy), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def is_int(value) -> bool:
    """Whether ``value`` is one integer (Python or numpy), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)


def is_positive(value) -> bool:
    """Whether ``value`` is a finite real number > 0."""
    return is_real(value) and bool(np.isfinite(value)) and value > 0


def check_int(name: str, value, minimum: int) -> int:
    """``value`` as an int if it is an integer >= ``minimum``, else a ValueError naming
    ``name``."""
    if not is_int(value) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_real(name: str, value) -> float:
    """``value`` as a float if it is one real number, else a TypeError naming ``name``."""
    if not is_real(value):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    return float(value)


def first_index(mask: np.ndarray) -> tuple[int, ...]:
    """Index of the first True entry of ``mask``."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


def index_text(name: str, index: tuple[int, ...]) -> str:
    """``name[i, j]`` (just ``name`` for a 0-d index)."""
    return f"{name}[{', '.join(map(str, index))}]" if index else name


def check_finite(value: np.ndarray, name: str, what: str | None = None) -> None:
    """Raises a ValueError naming the first NaN or inf entry of the array ``value``.

    ``name`` is the array's name in the message's "got" part; ``what`` (default ``name``)
    the owner, e.g. ``Box.lo must be finite, got lo[2] = nan``."""
    if not np.all(np.isfinite(value)):
        index = first_index(~np.isfinite(value))
        raise ValueError(
            f"{what or name} must be finite, got {index_text(name, index)} = "
            f"{float(value[index])!r}"
        )


def read_json_object(path: Path, keys: tuple[str, ...], what: str) -> dict:
    """The JSON object in the file ``path``, holding at least ``keys``; a ValueError saying
    that ``path`` is not ``what`` (e.g. "a saved funnel") otherwise."""
    try:
        data = json.loads(Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{str(path)!r} is not {what}: {err}") from err
    missing = [k for k in keys if not isinstance(data, dict) or k not in data]
    if missing:
        raise ValueError(f"{str(path)!r} is not {what}: it lacks {missing}")
    return data


def check_positive(name: str, value) -> float:
    """``value`` as a float if it is a finite real number > 0, else a ValueError naming
    ``name``."""
    if not is_positive(value):
        raise ValueError(f"{name} must be positive, got {value!r}")
    return float(value)


def check_real_values(name: str, values, labels, unit: str = "") -> np.ndarray:
    """``values`` as a float array: a TypeError unless each is a real number, a ValueError
    naming the first that is not finite by its entry of ``labels`` (e.g. ``offsets[1]``)."""
    if not all(is_real(v) for v in values):
        raise TypeError(f"{name} must hold real numbers{unit}, got {values!r}")
    array = np.asarray(values, dtype=float)
    bad = ~np.isfinite(array)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} must be finite, got {labels[i]} = {values[i]!r}")
    return array
