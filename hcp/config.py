"""Package settings: :func:`get_config`, :func:`set_config` and :func:`config_context`.

One setting today, ``cpu_tensors``: how a torch tensor on the CPU is computed on.

* ``"numpy"`` (the default): a CPU tensor of float16/32/64 is read as a numpy array sharing
  its memory and takes the numpy path; results come back as tensors. On a CPU the numpy path
  is the faster one, and it does not depend on torch's intra-op threads, whose per-operation
  barriers stall when another process holds a core (``benchmarks/bench_core.py --device cpu``
  measures both routes; see docs/pytorch.md).
* ``"torch"``: CPU tensors take the device code, as tensors on a GPU do (the same decisions
  bit for bit, in torch's own arithmetic); the tests use it to run that code without a GPU.

Settings are per thread, as scikit-learn's are: :func:`set_config` changes the calling thread's
settings, :func:`config_context` changes them inside a ``with`` block and restores them after
it, even when the block raises. A new thread starts from the defaults.

For example:

>>> import hcp
>>> hcp.get_config()["cpu_tensors"]
'numpy'
>>> with hcp.config_context(cpu_tensors="torch"):
...     hcp.get_config()["cpu_tensors"]
'torch'
>>> hcp.get_config()["cpu_tensors"]
'numpy'
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["get_config", "set_config", "config_context", "CPU_TENSOR_ROUTES"]

#: The values of ``cpu_tensors``.
CPU_TENSOR_ROUTES = ("numpy", "torch")

_DEFAULTS: dict[str, Any] = {"cpu_tensors": "numpy"}
_THREAD = threading.local()


def _settings() -> dict[str, Any]:
    """The calling thread's settings (created from the defaults on first use)."""
    settings = getattr(_THREAD, "settings", None)
    if settings is None:
        settings = _THREAD.settings = dict(_DEFAULTS)
    return settings


def get_config() -> dict[str, Any]:
    """The calling thread's settings, as a new dict (changing it changes nothing).

    Examples
    --------
    >>> sorted(get_config())
    ['cpu_tensors']
    """
    return dict(_settings())


def set_config(cpu_tensors: str | None = None) -> None:
    """Change the calling thread's settings; ``None`` leaves a setting as it is.

    Parameters
    ----------
    cpu_tensors : {"numpy", "torch"} or None
        How a torch tensor on the CPU is computed on (see the module doc).

    Examples
    --------
    >>> set_config(cpu_tensors="gpu")
    Traceback (most recent call last):
    ...
    ValueError: cpu_tensors: expected one of ('numpy', 'torch'), got 'gpu'
    """
    if cpu_tensors is not None:
        if not isinstance(cpu_tensors, str) or cpu_tensors not in CPU_TENSOR_ROUTES:
            raise ValueError(f"cpu_tensors: expected one of {CPU_TENSOR_ROUTES}, "
                             f"got {cpu_tensors!r}")
        _settings()["cpu_tensors"] = cpu_tensors


@contextmanager
def config_context(*, cpu_tensors: str | None = None) -> Iterator[None]:
    """Settings for the duration of a ``with`` block (of the calling thread), restored after.

    Blocks nest: the innermost wins, and each restores what was set when it was entered.

    Examples
    --------
    >>> with config_context(cpu_tensors="torch"):
    ...     with config_context(cpu_tensors="numpy"):
    ...         inner = get_config()["cpu_tensors"]
    ...     outer = get_config()["cpu_tensors"]
    >>> inner, outer
    ('numpy', 'torch')
    """
    before = get_config()
    set_config(cpu_tensors=cpu_tensors)
    try:
        yield
    finally:
        _settings().update(before)
