"""JSON persistence of fitted conformal classifiers (no pickle: nothing in a file is executed).

The estimators depend on this module, never the reverse: each public estimator class adds
itself to a registry with :func:`register`, and :func:`load_json` dispatches on the class name a
file holds. The file format is::

    {"format": "hcp-conformal", "version": 2, "class": "<class name>",
     "params": {...constructor parameters except estimator...},
     "fitted": {...fitted attributes...}}

Version 2 added HCP's ``rule`` and ``unattainable`` parameters and its fallback thresholds; a
version 1 file still loads, as the Algorithm 1 model it was (``rule="paper",
unattainable="keep"``, no fallback classes): an estimator class lists such defaults in
``_legacy_params`` and fills missing fitted arrays in ``_legacy_fitted``. HCP's per-scan gate
(``occupied_risk`` and its certificate) is new in version 2 as well.

The hooks a registered class offers (all public): ``saved_params()`` (the parameters a file
holds), ``check_params(n_classes)`` (the checks ``fit`` runs, returning the fitted
attributes the parameters determine) and ``check_saved_state(fitted, derived)`` (the fitted
arrays against each other and the parameters). A registered class that is not a classifier
(:class:`hcp.ConformalRiskControl`) loads through its own ``from_saved(params, fitted)``,
which checks what it saved. Parameter names come from the constructor's signature.

Arrays are stored as ``{"__ndarray__": [...], "dtype": "<f8"}``, non-finite floats as
``{"__float__": "inf"}`` and dicts with non-string keys as ``{"__items__": [[key, value], ...]}``.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from hcp._validation import check_integer

__all__ = ["FORMAT", "FORMAT_VERSION", "register", "register_value_type", "registered_classes",
           "dumps", "loads", "load_json", "saved_array", "saved_counts", "check_same",
           "check_infinite_where", "check_lowest_score", "LOWEST_LABEL_SCORE",
           "BUILTIN_ESTIMATOR_MODULES"]

FORMAT = "hcp-conformal"
FORMAT_VERSION = 2
#: Versions :func:`loads` reads (older ones through the classes' legacy defaults).
READABLE_VERSIONS = (1, 2)

_REGISTRY: dict[str, Any] = {}  # class name -> estimator class

#: The modules whose estimators register themselves on import. ``import hcp`` is lazy, so a
#: program may reach :func:`load_json` before any of them ran; they are imported (by name, so
#: that this module still imports none of them) the first time the registry is read.
BUILTIN_ESTIMATOR_MODULES = ("hcp.split", "hcp.class_conditional", "hcp.hierarchical",
                             "hcp.risk")


def _import_builtin_estimators() -> None:
    import importlib

    for module in BUILTIN_ESTIMATOR_MODULES:
        importlib.import_module(module)


def register(cls: type) -> type:
    """Class decorator: make ``cls`` loadable by :func:`load_json` under its class name."""
    _REGISTRY[cls.__name__] = cls
    return cls


def registered_classes() -> dict[str, type]:
    """The loadable estimator classes by name (a copy)."""
    _import_builtin_estimators()
    return dict(_REGISTRY)


_VALUE_TYPES: dict[str, type] = {}  # class name -> a parameter type with to_json/from_json


def register_value_type(cls: type) -> type:
    """Class decorator: let estimator parameters hold ``cls`` (e.g. :class:`hcp.LabelTree`),
    saved as ``{"__object__": "<class name>", "json": cls.to_json(value)}`` and read back with
    ``cls.from_json``."""
    _VALUE_TYPES[cls.__name__] = cls
    return cls


def _encode(value: Any) -> Any:
    """JSON-safe form: arrays keep their dtype, non-finite floats become strings, registered
    value types (:func:`register_value_type`) their own JSON text."""
    kind = type(value).__name__
    if _VALUE_TYPES.get(kind) is type(value):
        return {"__object__": kind, "json": getattr(value, "to_json")()}  # noqa: B009
    if isinstance(value, np.ndarray):
        encoded = {"__ndarray__": [_encode(v) for v in value.reshape(-1).tolist()],
                   "dtype": value.dtype.str}
        if value.ndim != 1:  # e.g. (class, group) tables; flat arrays keep the old form
            encoded["shape"] = list(value.shape)
        return encoded
    if isinstance(value, np.generic):
        return _encode(value.item())
    if isinstance(value, float) and not np.isfinite(value):
        return {"__float__": repr(value)}
    if isinstance(value, dict):
        if all(isinstance(k, str) for k in value):
            return {k: _encode(v) for k, v in value.items()}
        return {"__items__": [[_encode(k), _encode(v)] for k, v in value.items()]}
    if isinstance(value, list | tuple):
        return [_encode(v) for v in value]
    return value


#: Deepest nesting a valid file has (a per-class array inside ``params``); deeper is refused.
_MAX_DEPTH = 8
_TOP_FIELDS = ("format", "version", "class", "params", "fitted")
_ARRAY_KINDS = "biufUO"
_MAX_ITEMSIZE = 4 * 4096  # bytes per entry: class names of up to 4096 characters


def _json_type(value: Any) -> str:
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean",
            type(None): "null", int: "an integer", float: "a number"}.get(type(value), "?")


def _unique_object(pairs: list) -> dict:
    keys = [key for key, _ in pairs]
    if len(set(keys)) != len(keys):
        repeated = next(key for key in keys if keys.count(key) > 1)
        raise ValueError(f"text: repeated key {repeated!r}")
    return dict(pairs)


def _finite_float(text: str) -> float:
    value = float(text)
    if not np.isfinite(value):
        raise ValueError(f"text: number {text} overflows a float64")
    return value


def _no_constant(name: str) -> Any:
    raise ValueError(f"text: {name} is not JSON (non-finite numbers are stored as "
                     '{"__float__": "inf"})')


def _parse(text: Any) -> Any:
    if isinstance(text, bytes | bytearray):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as error:
            raise ValueError(f"text: not UTF-8 ({error})") from None
    if not isinstance(text, str):
        raise TypeError(f"text: expected the JSON text (a str), got {type(text).__name__}")
    try:
        return json.loads(text, object_pairs_hook=_unique_object, parse_float=_finite_float,
                          parse_constant=_no_constant)
    except RecursionError:
        raise ValueError("text: nested too deeply to be an hcp calibration file") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"text: not valid JSON ({error})") from None
    except ValueError as error:
        message = str(error)
        raise ValueError(message if message.startswith("text:") else
                         f"text: not valid JSON ({message})") from None


def _decode_leaf(value: Any, field: str) -> Any:
    if isinstance(value, dict) and "__float__" in value:
        if set(value) != {"__float__"} or value["__float__"] not in ("inf", "-inf", "nan"):
            raise ValueError(f"{field}: a non-finite float must be "
                             '{"__float__": "inf"}, "-inf" or "nan"')
        return float(value["__float__"])
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise ValueError(f"{field}: expected a number, string, boolean or null, "
                     f"got {_json_type(value)}")


def _decode_array(value: dict, field: str) -> np.ndarray:
    shape = value.get("shape")
    if set(value) - {"shape"} != {"__ndarray__", "dtype"}:
        raise ValueError(f"{field}: an array must have exactly the keys '__ndarray__' and 'dtype'"
                         " (and 'shape')")
    if shape is not None and (
        not isinstance(shape, list) or len(shape) > 4
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
    ):
        raise ValueError(f"{field}: an array's 'shape' must be a list of up to 4 sizes")
    try:
        dtype = np.dtype(value["dtype"]) if isinstance(value["dtype"], str) else None
    except (TypeError, ValueError):
        dtype = None
    if dtype is None or dtype.kind not in _ARRAY_KINDS or dtype.fields is not None or (
        dtype.itemsize > _MAX_ITEMSIZE
    ):
        raise ValueError(f"{field}: unsupported array dtype {value['dtype']!r}")
    data = value["__ndarray__"]
    if not isinstance(data, list) or any(isinstance(v, list) for v in data):
        raise ValueError(f"{field}: an array's '__ndarray__' must be a flat JSON array")
    items = [_decode_leaf(v, f"{field}[{i}]") for i, v in enumerate(data)]
    allowed = {"b": (bool,), "i": (int,), "u": (int,), "f": (int, float), "U": (str,),
               "O": (str, int, float, bool)}[dtype.kind]
    for i, item in enumerate(items):
        if not isinstance(item, allowed) or (isinstance(item, bool) and bool not in allowed):
            raise ValueError(f"{field}[{i}]: {item!r} is not a value of dtype {dtype.str}")
    try:
        if dtype.kind == "O":
            array = np.empty(len(items), dtype=object)
            array[:] = items
            return array
        array = np.array(items, dtype=dtype)
    except (OverflowError, ValueError):
        raise ValueError(f"{field}: values out of range for dtype {dtype.str}") from None
    if shape is None:
        return array
    if int(np.prod(shape)) != array.shape[0]:
        raise ValueError(f"{field}: {array.shape[0]} values do not fill shape {tuple(shape)}")
    return array.reshape(shape)


def _decode(value: Any, field: str = "text", depth: int = 0) -> Any:
    """Inverse of :func:`_encode`, refusing anything :func:`_encode` does not write."""
    if depth > _MAX_DEPTH:
        raise ValueError(f"{field}: nested too deeply")
    if isinstance(value, dict):
        if "__object__" in value:
            kind = value["__object__"]
            if set(value) != {"__object__", "json"} or not isinstance(value["json"], str) or (
                    not isinstance(kind, str) or kind not in _VALUE_TYPES):
                raise ValueError(f"{field}: an object must be {{'__object__': one of "
                                 f"{sorted(_VALUE_TYPES)}, 'json': <text>}}")
            try:
                return _VALUE_TYPES[kind].from_json(value["json"])  # type: ignore[attr-defined]
            except (TypeError, ValueError) as error:
                raise ValueError(f"{field}: {error}") from None
        if "__ndarray__" in value:
            return _decode_array(value, field)
        if "__float__" in value:
            return _decode_leaf(value, field)
        if "__items__" in value:
            items = value["__items__"]
            if set(value) != {"__items__"} or not isinstance(items, list) or not all(
                isinstance(pair, list) and len(pair) == 2 for pair in items
            ):
                raise ValueError(f"{field}: '__items__' must be a list of [key, value] pairs")
            keys = [_decode_leaf(key, f"{field} (a key)") for key, _ in items]
            if len(set(keys)) != len(keys):
                raise ValueError(f"{field}: repeated key in {keys}")
            return {key: _decode(item, f"{field}[{key!r}]", depth + 1)
                    for key, (_, item) in zip(keys, items, strict=True)}
        return {k: _decode(v, f"{field}.{k}", depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v, f"{field}[{i}]", depth + 1) for i, v in enumerate(value)]
    return _decode_leaf(value, field)


def _object_fields(payload: Any, field: str, expected: list[str] | tuple[str, ...]) -> dict:
    """``payload`` as a dict with exactly the ``expected`` keys (ValueError naming any other)."""
    if not isinstance(payload, dict) or any(k.startswith("__") for k in payload):
        raise ValueError(f"{field}: expected a JSON object, got {_json_type(payload)}")
    missing = [k for k in expected if k not in payload]
    if missing:
        raise ValueError(f"{field}: missing {missing[0]!r}")
    unknown = sorted(set(payload) - set(expected))
    if unknown:
        raise ValueError(f"{field}: unknown key {unknown[0]!r}")
    return payload


def dumps(model: Any) -> str:
    """Serialize a fitted estimator's parameters and fitted state (``estimator`` is not saved)."""
    model._check_fitted()
    params = model.saved_params()
    fitted = {name: getattr(model, name) for name in model._fitted_attributes}
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "class": type(model).__name__,
        "params": _encode(params),
        "fitted": _encode(fitted),
    }
    try:
        return json.dumps(payload, allow_nan=False)
    except TypeError as error:  # a parameter set after fit to something JSON cannot hold
        raise ValueError(f"params: cannot be saved as JSON ({error})") from None


def loads(text: str, estimator: Any = None, expected: type | None = None) -> Any:
    """Rebuild a fitted estimator from :func:`dumps` output; ``expected`` pins the class.

    Nothing is trusted: the format and version, every key, every parameter (through the checks
    ``fit`` runs), every fitted array (dtype, shape, finiteness) and their consistency with each
    other and with the parameters. Any problem is a ``ValueError`` naming the field.
    """
    if estimator is not None and not hasattr(estimator, "predict_proba"):
        raise TypeError("estimator: must have a predict_proba method (or pass None)")
    payload = _object_fields(_parse(text), "text", _TOP_FIELDS)
    if payload["format"] != FORMAT:
        raise ValueError(f"format: expected {FORMAT!r}, got {payload['format']!r}")
    version = payload["version"]
    if isinstance(version, bool) or not isinstance(version, int) or (
        version not in READABLE_VERSIONS
    ):
        raise ValueError(f"version: unsupported format version {version!r} "
                         f"(this hcp reads versions {list(READABLE_VERSIONS)})")
    name = payload["class"]
    if expected is not None and name != expected.__name__:
        raise ValueError(
            f"class: the file holds a {name}, not a {expected.__name__}; "
            "use hcp.load_json to dispatch on the class"
        )
    _import_builtin_estimators()
    if not isinstance(name, str) or name not in _REGISTRY:
        raise ValueError(f"class: unknown estimator class {name!r}")
    cls = _REGISTRY[name]
    param_names = [p for p in _constructor_parameters(cls) if p != "estimator"]
    if version != FORMAT_VERSION:
        _upgrade(cls, payload, version)
    params = _decode(_object_fields(payload["params"], "params", param_names), "params")
    optional = getattr(cls, "_optional_fitted_attributes", ())
    saved = payload["fitted"] if isinstance(payload["fitted"], dict) else {}
    fields = [a for a in cls._fitted_attributes if a in saved or a not in optional]
    fitted = _decode(_object_fields(payload["fitted"], "fitted", fields), "fitted")
    fitted.update({a: None for a in optional if a not in fitted})  # files from before
    if hasattr(cls, "from_saved"):  # not a classifier (hcp.risk.ConformalRiskControl)
        if estimator is not None:
            raise TypeError(f"estimator: a {name} has no base estimator (pass None)")
        return cls.from_saved(params, fitted)
    model = cls(estimator=estimator, **params)
    try:
        n_classes = check_integer(fitted["n_classes_"], "fitted.n_classes_", low=2)
        check_integer(fitted["n_calibration_"], "fitted.n_calibration_", low=0)
        _check_classes(fitted["classes_"], n_classes, estimator)
    except TypeError as error:
        raise ValueError(str(error)) from None
    try:
        derived = model.check_params(n_classes)
    except (TypeError, ValueError) as error:
        raise ValueError(f"params: {error}") from None
    try:
        model.check_saved_state(fitted, derived)
    except TypeError as error:
        raise ValueError(str(error)) from None
    for attribute, value in fitted.items():
        setattr(model, attribute, value)
    return model


def _constructor_parameters(cls: type) -> list[str]:
    """The names of ``cls``'s constructor parameters, sorted (as ``get_params`` lists them)."""
    import inspect

    init = getattr(cls, "__init__")  # noqa: B009 (the class's own, not an instance's)
    return sorted(name for name, parameter in inspect.signature(init).parameters.items()
                  if name != "self" and parameter.kind not in (parameter.VAR_POSITIONAL,
                                                               parameter.VAR_KEYWORD))


def _upgrade(cls: type, payload: dict, version: int) -> None:
    """Give an older file's missing parameters the meaning they had in its version, and let
    the class fill the fitted arrays that version did not store (in their JSON form)."""
    params, fitted = payload["params"], payload["fitted"]
    if isinstance(params, dict):
        legacy = getattr(cls, "_legacy_params", {}).get(version, {})
        payload["params"] = {**{k: v for k, v in legacy.items() if k not in params}, **params}
    if isinstance(fitted, dict):
        upgrade = getattr(cls, "_legacy_fitted", None)
        payload["fitted"] = (dict(fitted) if upgrade is None
                             else upgrade(dict(fitted), version, payload["params"]))


def _check_classes(classes: Any, n_classes: int, estimator: Any) -> None:
    array = saved_array(classes, "classes_", "biufUO", (n_classes,))
    if len({item for item in array.tolist()}) != n_classes:
        raise ValueError(f"fitted.classes_: repeated label in {array.tolist()}")
    if estimator is not None and hasattr(estimator, "classes_") and not np.array_equal(
        np.asarray(estimator.classes_), array
    ):
        raise ValueError(
            f"estimator: its classes_ {np.asarray(estimator.classes_).tolist()} differ from the "
            f"saved fitted.classes_ {array.tolist()}"
        )


def saved_array(
    value: Any,
    name: str,
    kinds: str,
    shape: tuple[int, ...],
    *,
    nan: bool = False,
    negative_inf: bool = False,
    positive_inf: bool = False,
) -> np.ndarray:
    """Check a decoded fitted array: dtype kind, shape, and which non-finite values are legal.

    ``kinds`` are numpy dtype kinds (``"f"`` float, ``"i"`` int, ``"b"`` bool, ...); float and
    int arrays come back as native float64/int64, so a loaded model computes as a fitted one.
    """
    field = f"fitted.{name}"
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{field}: expected an array, got {value!r:.60}")
    if value.dtype.kind not in kinds:
        raise ValueError(f"{field}: expected dtype kind {kinds!r}, got {value.dtype.str}")
    if value.shape != shape:
        raise ValueError(f"{field}: expected shape {shape}, got {value.shape}")
    if value.dtype.kind == "f":
        value = value.astype(np.float64)
        illegal = (np.isnan(value) & (not nan)) | ((value == -np.inf) & (not negative_inf)) | (
            (value == np.inf) & (not positive_inf)
        )
        if illegal.any():
            index = int(np.flatnonzero(illegal)[0])
            raise ValueError(f"{field}: entry {index} is {value[index]}, not a legal value")
    elif value.dtype.kind in "iu":
        value = value.astype(np.int64)
    return value


def saved_counts(value: Any, name: str, n_classes: int) -> np.ndarray:
    """A fitted ``(K,)`` array of non-negative int64 counts."""
    counts = saved_array(value, name, "iu", (n_classes,))
    if (counts < 0).any():
        index = int(np.flatnonzero(counts < 0)[0])
        raise ValueError(f"fitted.{name}: entry {index} is {counts[index]}, expected a count >= 0")
    return counts


def check_same(value: np.ndarray, expected: np.ndarray, name: str, source: str) -> None:
    """A fitted array must equal what the parameters (or the other fitted arrays) imply."""
    if value.shape != expected.shape or not np.array_equal(value, expected, equal_nan=True):
        raise ValueError(
            f"fitted.{name}: {value.tolist()} is inconsistent with {source} "
            f"(expected {expected.tolist()})"
        )


#: Below every label score (LAC, APS, RAPS, top-k are >= 0, or a rounding below it for rows
#: that sum to 1 within the tolerance): a saved threshold under it is corrupt.
LOWEST_LABEL_SCORE = -1.0


def check_lowest_score(thresholds: np.ndarray, lowest: float, name: str, what: str) -> None:
    """Thresholds are scores: a finite one below the lowest score ``what`` can give (e.g.
    -9.2e18 from an edited file) is refused."""
    low = np.isfinite(thresholds) & (thresholds < lowest)
    if low.any():
        index = int(np.flatnonzero(low)[0])
        raise ValueError(
            f"fitted.{name}: entry {index} is {thresholds[index]}, below {lowest:g}, the lowest "
            f"{what} can be"
        )


def check_infinite_where(thresholds: np.ndarray, infinite: np.ndarray, name: str) -> None:
    """Thresholds are +inf exactly where the conformal rank exceeds the group's count."""
    wrong = np.isinf(thresholds) != infinite
    if wrong.any():
        index = int(np.flatnonzero(wrong)[0])
        raise ValueError(
            f"fitted.{name}: entry {index} is {thresholds[index]}, but the saved counts and "
            f"error rates give {'+inf' if infinite[index] else 'a finite threshold'}"
        )


def load_json(text: str, estimator: Any = None) -> Any:
    """Load any hcp conformal classifier saved with ``to_json``.

    Examples
    --------
    >>> import numpy as np, hcp
    >>> P = np.array([[0.8, 0.2], [0.3, 0.7], [0.6, 0.4]])
    >>> model = hcp.SplitConformalClassifier(alpha=0.5).fit(P, [0, 1, 0])
    >>> type(hcp.load_json(model.to_json())).__name__
    'SplitConformalClassifier'
    """
    return loads(text, estimator=estimator)
