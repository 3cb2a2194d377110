"""Checks of scalar and per-class parameters (α, integers, flags, class indices, sets) shared
by every estimator; :mod:`hcp._validation` re-exports them beside the array checks."""

from __future__ import annotations

import numbers
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np


def _first_index(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _is_bool(value: Any) -> bool:
    return isinstance(value, bool | np.bool_)


def _show(value: Any) -> str:
    """A value as a message shows it: numpy scalars as plain numbers (1e+20, not np.float64)."""
    if isinstance(value, np.generic):
        value = value.item()
    return repr(value)


def check_real(
    value: Any,
    name: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """Validate a finite real number (not a bool) in ``[low, high]`` (ends open if asked).

    Examples
    --------
    >>> check_real(0.5, "penalty", low=0)
    0.5
    >>> check_real(float("nan"), "penalty", low=0)
    Traceback (most recent call last):
    ...
    ValueError: penalty: must be a finite number >= 0, got nan
    """
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if _is_bool(value) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a real number, got {_show(value)}")
    number = float(value)
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        bounds.append(f"{'<' if high_open else '<='} {high:g}")
    wanted = "a finite number" + (" " + " and ".join(bounds) if bounds else "")
    inside = np.isfinite(number)
    if inside and low is not None:
        inside = number > low if low_open else number >= low
    if inside and high is not None:
        inside = number < high if high_open else number <= high
    if not inside:
        raise ValueError(f"{name}: must be {wanted}, got {number!r}")
    return number


def check_integer(value: Any, name: str, *, low: int | None = None) -> int:
    """Validate an integer (a Python or numpy int, not a bool and not a float) ``>= low``.

    Examples
    --------
    >>> check_integer(2, "k_reg", low=0)
    2
    >>> check_integer(1.5, "k_reg", low=0)
    Traceback (most recent call last):
    ...
    TypeError: k_reg: expected an integer, got 1.5
    """
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if _is_bool(value) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an integer, got {_show(value)}")
    if low is not None and int(value) < low:
        raise ValueError(f"{name}: must be >= {low}, got {int(value)}")
    return int(value)


def check_flag(value: Any, name: str) -> bool:
    """Validate a boolean switch (``True``/``False``, numpy bools too; not 0/1 or strings)."""
    if not _is_bool(value):
        raise TypeError(f"{name}: expected True or False, got {_show(value)}")
    return bool(value)


def check_random_state(value: Any, name: str = "random_state") -> int | None:
    """Validate the key of the randomized scores' uniforms: None or an integer ``>= 0``.

    A numpy Generator is refused: the uniforms are a function of the row and this key
    (:func:`hcp.scores.score_uniforms`), so that they are reproducible and can be saved.
    """
    if value is None:
        return None
    if _is_bool(value) or not isinstance(value, numbers.Integral):
        raise TypeError(
            f"{name}: expected None or a non-negative integer (a Generator cannot key the "
            f"uniforms), got {_show(value):.60}"
        )
    return check_integer(value, name, low=0)


def check_alpha(alpha: Any, name: str = "alpha") -> float:
    """Validate a scalar error rate strictly inside (0, 1)."""
    if isinstance(alpha, np.ndarray) and alpha.ndim == 0:
        alpha = alpha[()]
    if _is_bool(alpha) or not isinstance(alpha, numbers.Real):
        raise TypeError(f"{name}: expected a number in (0, 1), got {_show(alpha)}")
    value = float(alpha)
    if not (0.0 < value < 1.0):
        raise ValueError(f"{name}: must lie strictly between 0 and 1, got {value}")
    return value


def check_class_alpha(alpha: Any, n_classes: int, name: str = "alpha") -> np.ndarray:
    """Validate a scalar or per-class error rate and return a float64 array of length K."""
    if np.ndim(alpha) == 0:
        return np.full(n_classes, check_alpha(alpha, name), dtype=np.float64)
    if isinstance(alpha, list | tuple) and any(_is_bool(a) for a in alpha):
        index = next(i for i, a in enumerate(alpha) if _is_bool(a))
        raise TypeError(f"{name}: entry {index} is {alpha[index]!r}, expected a number in (0, 1)")
    raw = np.asarray(alpha)
    if raw.dtype.kind not in "iuf":
        raise TypeError(f"{name}: expected numbers in (0, 1), got dtype {raw.dtype}")
    array = np.array(raw, dtype=np.float64)  # a copy: callers may edit the result
    if array.ndim != 1 or array.shape[0] != n_classes:
        raise ValueError(
            f"{name}: expected a scalar or an array of length {n_classes} (one per class), "
            f"got shape {array.shape}"
        )
    bad = ~((array > 0) & (array < 1))
    if bad.any():
        index = _first_index(bad)
        raise ValueError(
            f"{name}: entry {index} is {array[index]}, must lie strictly between 0 and 1"
        )
    return array


def check_score_params(score_params: Any, allowed: set[str], score: str) -> dict:
    """Validate the extra arguments of a label score (names and values); return a new dict.

    ``randomized`` must be a bool, ``random_state`` a seed (:func:`check_random_state`),
    ``penalty`` a finite number ``>= 0`` and ``k_reg`` an integer ``>= 0``.
    """
    if score_params is None:
        return {}
    if not isinstance(score_params, dict):
        raise TypeError(f"score_params: expected a dict or None, got {_show(score_params)}")
    params = dict(score_params)
    unknown = set(params) - allowed
    if unknown:
        raise ValueError(
            f"score_params: {sorted(map(str, unknown))} not accepted by score {score!r} "
            f"(accepted: {sorted(allowed) or 'none'})"
        )
    checks: dict[str, Callable[[Any, str], Any]] = {
        "randomized": check_flag,
        "random_state": check_random_state,
        "penalty": lambda v, n: check_real(v, n, low=0),
        "k_reg": lambda v, n: check_integer(v, n, low=0),
    }
    for key, value in params.items():
        checks[key](value, f"score_params[{key!r}]")
    return params


def check_class_index(value: Any, n_classes: int, name: str) -> int:
    """Validate one class index."""
    if _is_bool(value) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an integer class index, got {_show(value)}")
    if not 0 <= int(value) < n_classes:
        raise ValueError(f"{name}: class {value} is outside 0..{n_classes - 1}")
    return int(value)


def check_class_set(values: Any, n_classes: int, name: str) -> np.ndarray:
    """Validate an index or a collection of distinct class indices; return a sorted int array."""
    if isinstance(values, np.ndarray) and values.ndim == 0:
        values = values[()]
    if isinstance(values, numbers.Integral) and not _is_bool(values):
        values = [values]
    if isinstance(values, str | bytes | dict) or not isinstance(values, Iterable):
        raise TypeError(
            f"{name}: expected a class index or a collection of them, got {_show(values)}"
        )
    items = [check_class_index(v, n_classes, name) for v in values]
    if len(set(items)) != len(items):
        raise ValueError(f"{name}: repeated class index in {items}")
    return np.array(sorted(items), dtype=np.int64)


def check_sets(sets: Any, name: str = "sets") -> Any:
    """Validate a ``(n, K)`` boolean prediction-set array: numpy (anything array-like is read
    as numpy) or an Array API array, which is returned as it is (the same checks)."""
    import array_api_compat  # (not hcp._array_api, which builds on this module)

    foreign = array_api_compat.is_array_api_obj(sets) and not isinstance(sets, np.ndarray)
    array = sets if foreign else np.asarray(sets)
    if array.dtype != array_api_compat.array_namespace(array).bool:
        raise TypeError(f"{name}: expected a boolean array (n, K), got dtype {array.dtype}")
    if len(array.shape) != 2:
        raise ValueError(f"{name}: expected a 2-D array (n, K), got shape {tuple(array.shape)}")
    return array


def check_n_classes(probabilities: np.ndarray, expected: int, name: str = "X") -> None:
    """Check that probabilities have the number of classes seen at fit time."""
    if probabilities.shape[1] != expected:
        raise ValueError(
            f"{name}: has {probabilities.shape[1]} classes, the estimator was fitted with "
            f"{expected}"
        )
