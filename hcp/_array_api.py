"""Array API dispatch: an input's own namespace and device for results, numpy's decisions.

hcp dispatches on the type of its input, with no global switch (scikit-learn asks for
``sklearn.set_config(array_api_dispatch=True)``; a conformal calibrator has no legacy
behaviour to protect, so a torch tensor simply gives torch results). numpy arrays, lists and
other array-likes take the numpy path unchanged. Any other Array API array (torch on any
device, array-api-strict, CuPy, JAX …) is recognised by :mod:`array_api_compat`, which never
imports a library the caller has not imported.

Exactness. The numpy path defines every decision; the device path reproduces it bit for bit:

* LAC comparisons ``1 - float64(p) <= t`` are made as ``p >= floor(t)`` in the input's own
  dtype (:func:`hcp._sets.lac_floors`), which is exact on any IEEE device.
* Calibration scores ``1 - float64(p_y)`` are one correctly rounded subtraction; their order
  statistics are taken with a stable device sort (exact: no interpolation, no float32 ranks).
* Scores with logarithms or long sums (``kl``, ``occupied``) are computed on the device in
  float64 and only rows within a margin of a threshold (far wider than any rounding
  difference between math libraries) are recomputed on the host with the numpy code; the few
  calibration rows of the rare classes are scored on the host.
* Scores built on cumulative sums of sorted rows (``aps``, ``raps``) and the randomized ones
  are computed on the host (a device scan may associate its sums differently); ``topk``
  likewise. The result still comes back on the input's device.

The fitted state (thresholds, counts) stays numpy float64 on the host, so a model fitted on a
GPU saves to the same JSON and predicts the same sets on numpy input.

CPU tensors. By default a torch tensor of float16/32/64 on the CPU is read as a numpy array
sharing its memory and takes the numpy path; results come back as tensors. The setting
``hcp.config_context(cpu_tensors="torch")`` sends CPU tensors through the device code instead
(:mod:`hcp.config`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hcp.config import get_config

__all__ = [
    "foreign_namespace",
    "namespace_of",
    "to_numpy",
    "from_numpy",
    "numpy_dtype",
]

#: A device score within this relative distance of a threshold is recomputed on the host.
#: Differences between math libraries are a few ulps (~1e-15 relative); this is 1e6 times that.
SCREEN_MARGIN = 1e-9

#: Rows per device block in ``predict_set``: bounds the float64 temporaries of a block
#: (2^20 rows x 20 classes x 8 bytes = 168 MB) while keeping GPU kernels large; on a CPU
#: device a block of 2^16 rows stays in cache between the passes over it.
DEVICE_BLOCK_ROWS = 1 << 20
CPU_BLOCK_ROWS = 1 << 16


def block_rows_for(device: Any) -> int:
    """Rows per block on ``device`` (CPU devices use cache-sized blocks)."""
    return CPU_BLOCK_ROWS if "cpu" in str(device).lower() else DEVICE_BLOCK_ROWS


def contiguous(block: Any) -> Any:
    """A torch block made C-contiguous (rows of a ``(K, V)`` volume's transpose are strided;
    reductions over the class axis run several times faster on contiguous rows); other
    namespaces are returned as they are (the standard has no layout control)."""
    import array_api_compat

    if array_api_compat.is_torch_array(block):
        return block.contiguous()
    return block


def _is_numpy_like(value: Any) -> bool:
    return value is None or isinstance(
        value, np.ndarray | np.generic | list | tuple | int | float | bool
    )


def refuse_meta(array: Any, name: str | None = None) -> None:
    """Refuse a tensor on torch's ``meta`` device: it has a shape and a dtype but no values
    (every computation on it fails deep inside, as torch's ``.item()`` error)."""
    if getattr(getattr(array, "device", None), "type", None) == "meta":
        raise ValueError(
            f"{'' if name is None else name + ': '}a {getattr(array, 'dtype', '')} tensor of "
            f"shape {tuple(array.shape)} on the 'meta' device holds no values; create it on a "
            "real device (e.g. 'cpu')"
        )


def foreign_namespace(*arrays: Any) -> Any:
    """The Array API namespace of the first non-numpy array among ``arrays``, else ``None``.

    ``None`` means "take the numpy path". Nothing is imported: a torch tensor can only exist
    if the caller imported torch.

    Examples
    --------
    >>> import numpy as np
    >>> foreign_namespace(np.ones((2, 2)), [0, 1]) is None
    True
    """
    for value in arrays:
        if _is_numpy_like(value):
            continue
        import array_api_compat

        if array_api_compat.is_numpy_array(value) or not array_api_compat.is_array_api_obj(value):
            continue
        refuse_meta(value)
        return array_api_compat.array_namespace(value)
    return None


_HOST_TORCH_DTYPES = ("torch.float16", "torch.float32", "torch.float64")


def host_view(array: Any) -> np.ndarray | None:
    """A CPU torch tensor of a numpy float dtype as a numpy array sharing its memory, else
    None (also None under ``hcp.config_context(cpu_tensors="torch")``, see :mod:`hcp.config`)."""
    if get_config()["cpu_tensors"] != "numpy":
        return None
    import array_api_compat

    if (not array_api_compat.is_torch_array(array) or array.device.type != "cpu"
            or str(array.dtype) not in _HOST_TORCH_DTYPES):
        return None
    return array.detach().resolve_neg().numpy()


def namespace_of(array: Any) -> Any:
    """The Array API namespace an algorithm written once runs in for ``array``: the array's own
    (torch, array-api-strict, …), or numpy's through :mod:`array_api_compat` (which gives numpy
    1.x the standard's names, ``isdtype``, ``astype``, ``permute_dims``, ``bool``, and returns
    plain numpy arrays), as scikit-learn's ``get_namespace`` does.

    Examples
    --------
    >>> import numpy as np
    >>> xp = namespace_of(np.zeros(2))
    >>> type(xp.astype(np.zeros(2), xp.int64)).__name__
    'ndarray'
    """
    xp = foreign_namespace(array)
    if xp is not None:
        return xp
    import array_api_compat.numpy

    return array_api_compat.numpy


def as_host(value: Any) -> Any:
    """An Array API array (a tensor on any device) as numpy; anything else as it is."""
    return to_numpy(value) if foreign_namespace(value) is not None else value


def device_of(array: Any) -> Any:
    """The device an Array API array lives on."""
    import array_api_compat

    return array_api_compat.device(array)


def to_numpy(array: Any) -> np.ndarray:
    """Host numpy copy of an Array API array (torch bfloat16 becomes float32, exactly)."""
    import array_api_compat

    if array_api_compat.is_torch_array(array):
        tensor = array.detach()
        if str(tensor.dtype) == "torch.bfloat16":
            tensor = tensor.float()
        return tensor.cpu().numpy()
    try:
        return np.from_dlpack(array)
    except (TypeError, RuntimeError, BufferError, ValueError, AttributeError):
        pass
    xp = array_api_compat.array_namespace(array)
    cpu = array_api_compat.to_device(array, "cpu") if hasattr(xp, "__name__") else array
    return np.asarray(cpu)


def from_numpy(array: np.ndarray, xp: Any, device: Any) -> Any:
    """An array of namespace ``xp`` on ``device`` holding the values of a numpy array."""
    return xp.asarray(np.ascontiguousarray(array), device=device)


_DTYPE_NAMES = ("float16", "float32", "float64")


def numpy_dtype(xp: Any, dtype: Any) -> np.dtype:
    """The numpy dtype of a floating Array API dtype (float16/32/64)."""
    for name in _DTYPE_NAMES:
        if hasattr(xp, name) and dtype == getattr(xp, name):
            return np.dtype(name)
    raise TypeError(f"dtype {dtype} has no exact numpy counterpart among {_DTYPE_NAMES}")


# -- validation on the device -------------------------------------------------------------
def device_probabilities(probabilities: Any, xp: Any, name: str,
                         check_values: bool = True) -> Any:
    """Check a ``(n, K)`` probability array where it lives; return it (bfloat16 → float32,
    integers → float64, other floats unchanged). ``check_values=False`` checks only shape and
    dtype (the caller checks values block by block with :func:`check_device_values`)."""
    shape = tuple(probabilities.shape)
    if len(shape) != 2:
        raise ValueError(f"{name}: expected a 2-D array (n, K), got shape {shape}")
    if shape[1] < 2:
        raise ValueError(f"{name}: expected at least 2 classes, got shape {shape}")
    dtype = probabilities.dtype
    if str(dtype) == "torch.bfloat16":
        # Exact in float32; rows the float32 tolerance doubts are decided on the host, where
        # float32 rows holding bfloat16 values get bfloat16's tolerance.
        probabilities = xp.astype(probabilities, xp.float32)
    elif xp.isdtype(dtype, "integral"):
        probabilities = xp.astype(probabilities, xp.float64)
    elif not xp.isdtype(dtype, "real floating"):
        raise TypeError(f"{name}: expected a real-valued array, got dtype {dtype}")
    if check_values:
        check_device_values(probabilities, xp, name)
    return probabilities


def check_device_values(block: Any, xp: Any, name: str, offset: int = 0) -> None:
    """NaN / negative / row-sum checks of device rows, with the numpy path's decisions.

    Two reductions on the device and one host read. When a check fails, or a row sum lies
    within rounding of the tolerance, the block is checked on the host by the numpy code, so
    the errors (and the accept / reject decision) are exactly the numpy path's.
    """
    from hcp._validation import BLOCK_ROWS, SUM_TOLERANCE, check_probability_values

    if block.shape[0] == 0:
        return
    tolerance = SUM_TOLERANCE[numpy_dtype(xp, block.dtype)]
    # Row sums as a matrix-vector product (the numpy path does the same with BLAS): float64
    # rows in float64, the others in float32, whose rounding (~K x 6e-8) stays far inside the
    # doubt band below.
    wide = block.dtype == xp.float64
    work = block if wide or block.dtype == xp.float32 else xp.astype(block, xp.float32)
    ones = xp.ones(block.shape[1], dtype=work.dtype, device=device_of(block))
    sums = xp.matmul(work, ones)
    doubt = 1e-12 if wide else 1e-5
    # Rows that fail, or pass within the doubt band of the tolerance, are decided on the
    # host; a NaN sum fails the comparison and lands there too.
    doubtful = ~(xp.abs(sums - 1.0) < tolerance - doubt)
    if bool(xp.any(doubtful) | (xp.min(block) < 0)):
        # The numpy checks on a host copy, in the numpy path's own blocks (device blocks are
        # multiples of them), so the first error raised is the one numpy input would raise.
        host = to_numpy(block)
        for start in range(0, host.shape[0], BLOCK_ROWS):
            check_probability_values(host[start : start + BLOCK_ROWS], name, offset + start)


def device_labels(labels: Any, n_classes: int, n_rows: int, xp: Any, device: Any) -> Any:
    """Validate class labels (numpy or device) and return them as int64 on ``device``."""
    from hcp._validation import check_labels

    if foreign_namespace(labels) is None:
        return from_numpy(check_labels(labels, n_classes, n_rows, name="y"), xp, device)
    label_xp = foreign_namespace(labels)
    shape = tuple(labels.shape)
    if len(shape) != 1 or shape[0] != n_rows or not label_xp.isdtype(labels.dtype, "integral"):
        # Wrong shape or a float dtype: the numpy checks give the message (or accept
        # integral floats) — labels are small next to the probabilities.
        return from_numpy(check_labels(to_numpy(labels), n_classes, n_rows, name="y"), xp, device)
    if shape[0] and bool(xp.any((labels < 0) | (labels >= n_classes))):
        check_labels(to_numpy(labels), n_classes, n_rows, name="y")  # raises with the position
    return xp.astype(labels, xp.int64)


# -- exact order statistics on the device -------------------------------------------------
def sorted_group_counts(groups: Any, n_groups: int) -> np.ndarray:
    """Rows per group of an Array API array of groups (negative groups not counted), counted
    where it lives by one sort and two searches; the counts come back as numpy int64."""
    counts = np.zeros(n_groups, dtype=np.int64)
    if groups.shape[0] == 0:
        return counts
    xp = foreign_namespace(groups)
    ids = xp.arange(n_groups, dtype=groups.dtype, device=device_of(groups))
    sorted_groups = xp.sort(groups)
    right = xp.searchsorted(sorted_groups, ids, side="right")
    left = xp.searchsorted(sorted_groups, ids, side="left")
    return to_numpy(right - left).astype(np.int64)


def sorted_kth_smallest_by_group(scores: Any, groups: Any, ranks: np.ndarray, n_groups: int,
                                 counts: np.ndarray) -> np.ndarray:
    """:func:`hcp.quantile.kth_smallest_by_group` of an Array API array of scores, where it
    lives: the same float64 values, by one stable sort by score, one stable sort by group and
    one gather of the wanted positions."""
    xp = foreign_namespace(scores)
    ranks = np.asarray(ranks, dtype=np.int64)
    result = np.full(n_groups, np.nan)
    if n_groups == 0:
        return result
    result[ranks > counts] = np.inf
    wanted = np.flatnonzero((ranks >= 1) & (ranks <= counts))
    if wanted.size == 0:
        return result
    if groups is not None:
        used = groups >= 0
        scores, groups = scores[used], groups[used]
    by_score = xp.argsort(scores, stable=True)
    ordered = xp.take(scores, by_score)
    if groups is not None and n_groups > 1:
        by_group = xp.argsort(xp.take(groups, by_score), stable=True)
        ordered = xp.take(ordered, by_group)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    positions = from_numpy(starts[wanted] + ranks[wanted] - 1, xp, device_of(scores))
    result[wanted] = to_numpy(xp.take(ordered, positions)).astype(np.float64)
    return result


# -- decisions with host screening --------------------------------------------------------
def screened_at_most(block: Any, device_scores: Any, limit: float, host_scores, xp: Any) -> Any:
    """``host_scores(rows) <= limit`` for every row, decided on the device where safe.

    ``device_scores`` are the device's float64 scores of ``block``; rows within
    :data:`SCREEN_MARGIN` of ``limit`` are rescored on the host with ``host_scores`` (the numpy
    definition), so the decisions are the numpy path's exactly.
    """
    margin = SCREEN_MARGIN * (1.0 + abs(limit))
    decided = device_scores <= limit
    near = xp.abs(device_scores - limit) <= margin
    if bool(xp.any(near)):
        rows = xp.nonzero(near)[0]
        exact = host_scores(to_numpy(xp.take(block, rows, axis=0))) <= limit
        exact_xp = from_numpy(exact, xp, device_of(block))
        decided = scatter_rows(decided, rows, exact_xp, xp)
    return decided


def scatter_rows(target: Any, rows: Any, values: Any, xp: Any) -> Any:
    """``target[rows] = values`` (``rows`` increasing, along the first axis of a 1-D or 2-D
    ``target``) for namespaces with and without in-place integer-array assignment."""
    try:
        target[rows] = values
        return target
    except (TypeError, ValueError, IndexError):
        pass
    device = device_of(target)
    if rows.shape[0] == 0:
        return target
    positions = xp.arange(target.shape[0], device=device)
    match = xp.clip(xp.searchsorted(rows, positions), 0, rows.shape[0] - 1)
    hit = xp.take(rows, match) == positions
    filled = xp.take(values, match, axis=0)
    if len(target.shape) == 2:
        hit = hit[:, None]
    return xp.where(hit, filled, target)


def on_host(function, probabilities: Any, *args: Any, **kwargs: Any) -> Any:
    """``function`` (a numpy score) of a device array, computed on the host with the numpy
    code — so its values are numpy's exactly — and returned on the input's device."""
    xp, device = foreign_namespace(probabilities), device_of(probabilities)
    result = function(to_numpy(probabilities), *map(as_host, args),
                      **{key: as_host(value) for key, value in kwargs.items()})
    return from_numpy(result, xp, device)


def take_labels(probabilities: Any, labels: Any, xp: Any) -> Any:
    """``probabilities[i, labels[i]]`` for every row, in the input dtype."""
    return xp.take_along_axis(probabilities, labels[:, None], axis=1)[:, 0]


def host_fallback(function, xp: Any, device: Any):
    """Wrap a numpy block function so it takes and returns device arrays (via the host)."""
    return lambda block: from_numpy(function(to_numpy(block)), xp, device)
