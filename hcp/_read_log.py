"""Fingerprints of what a streaming fit reads, to refuse inputs that change between passes.

:func:`fingerprint` is a cheap summary of arrays; :class:`ReadLog` records each item's on a
fit's first pass and compares every later pass with it. Both are public as
``hcp.streaming.fingerprint`` and ``hcp.streaming.ReadLog`` (:func:`hcp.streaming.fit_streaming`,
:func:`hcp.occ.fit_stream` and :func:`hcp.occ.distributed.fit_dask` use them).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

__all__ = ["ReadLog", "fingerprint"]


def fingerprint(*arrays: Any, portable: bool = False) -> tuple:
    """A cheap fingerprint of arrays: shape, dtype and a checksum of the bytes of each.

    A memory map of a file (``np.load(path, mmap_mode="r")``, as
    :func:`hcp.occ.datasets.read_probabilities` returns for a ``.npy``) is fingerprinted by
    the file's path, size, modification time and inode instead, which costs no read. With
    ``portable`` (a fingerprint compared with one taken in another process, maybe on another
    machine mounting the same files: :func:`hcp.occ.distributed.fit_dask`'s workers), the
    path and inode, which differ between machines and mounts, give way to the file's status
    change time (``st_ctime_ns``, set by the kernel on every write, rename or ``touch``, and
    the same wherever the file is mounted) and the view's place in the mapping: still no
    read.
    Otherwise the checksum is CRC-32 of the bytes for arrays up to 4 MiB (labels, masks); a
    larger array is cut into 512-byte blocks whose 64-bit words are summed (wrap-around), and
    the CRC-32 of those block sums is taken: one vectorized pass at memory speed (about 8 ms
    for a SemanticKITTI float16 volume) that tells a re-read scan from a changed one (another
    file, rewritten or shifted values, a NaN written in) but is no defence against a forgery
    made to collide. ``None`` entries stay ``None``; an array of another namespace (a torch
    tensor) gives its shape and dtype only, since reading it to the host would cost more than
    the pass.

    Examples
    --------
    >>> a = np.zeros((2, 3), dtype=np.float16)
    >>> fingerprint(a) == fingerprint(a.copy())
    True
    >>> b = a.copy(); b[1, 2] = np.nan
    >>> fingerprint(a) == fingerprint(b)
    False
    """
    return tuple(None if array is None else _array_fingerprint(array, portable)
                 for array in arrays)


_CRC_BYTES = 4 << 20  # up to this size the CRC of every byte; above, of 512-byte block sums
_BLOCK_WORDS = 64


def _array_fingerprint(array: Any, portable: bool = False) -> tuple:
    import zlib

    if not isinstance(array, np.ndarray) and hasattr(array, "__dlpack__"):
        return (tuple(array.shape), str(array.dtype))
    values = np.asarray(array)
    filename = array.filename if isinstance(array, np.memmap) else None
    if filename and portable:
        info = os.stat(filename)
        return (values.shape, values.dtype.str, values.strides, "mapped", array.offset,
                _offset_in_mapping(values), info.st_size, info.st_mtime_ns, info.st_ctime_ns)
    if filename:
        # a memory-mapped file: its identity, size and modification time, without reading it
        info = os.stat(filename)
        return (values.shape, values.dtype.str, values.strides, filename, array.offset,
                info.st_size, info.st_mtime_ns, info.st_ino, info.st_dev)
    if not (values.flags.c_contiguous or values.flags.f_contiguous):
        values = np.ascontiguousarray(values)
    raw = values.reshape(-1, order="A").view(np.uint8)  # the bytes in memory order
    if raw.size <= _CRC_BYTES:
        return values.shape, values.dtype.str, zlib.crc32(raw.data)
    whole = raw.size - raw.size % (8 * _BLOCK_WORDS)
    blocks = raw[:whole].view(np.uint64).reshape(-1, _BLOCK_WORDS).sum(axis=1,
                                                                       dtype=np.uint64)
    return values.shape, values.dtype.str, zlib.crc32(blocks.data), zlib.crc32(raw[whole:].data)


def _offset_in_mapping(values: np.ndarray) -> int | None:
    """Bytes from the start of a memory map's mapping to a view's first element (``None``
    when the array does not end in a mapping)."""
    import mmap

    root = values
    while isinstance(root.base, np.ndarray):
        root = root.base
    if not isinstance(root.base, mmap.mmap):
        return None
    return int(values.__array_interface__["data"][0] - root.__array_interface__["data"][0])


class ReadLog:
    """What each pass of a streaming fit read, to refuse data that changes between passes.

    The first pass records each item's :func:`fingerprint` (and their number); every later
    pass must read the same: a scan rewritten, truncated or swapped between two reads would
    otherwise mix two datasets in one calibration (a gate from one read, thresholds from the
    next), or skip the checks that only the first pass runs.

    Examples
    --------
    >>> log = ReadLog("scans")
    >>> for _ in range(2):
    ...     log.start_pass()
    ...     log.check(0, "scan 0", (3,))
    ...     log.end_pass()
    >>> log.start_pass(); log.check(0, "scan 0", (4,))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: scan 0: changed between passes of the calibration (pass 3 read other data ...
    """

    def __init__(self, name: str):
        self.name = name
        self.passes = 0
        self.recorded: list = []
        self.n_items: int | None = None
        self._read = 0

    def start_pass(self) -> None:
        self.passes += 1
        self._read = 0

    def check(self, index: int, item_name: str, print_: tuple) -> None:
        """Record (first pass) or compare (later passes) item ``index``'s fingerprint."""
        self._read = max(self._read, index + 1)
        if self.n_items is None:
            if index == len(self.recorded):
                self.recorded.append(print_)
                return
        if index >= len(self.recorded):
            raise ValueError(
                f"{item_name}: pass {self.passes} of the calibration read more {self.name} than "
                f"pass 1 ({len(self.recorded)}); the {self.name} must not change while they "
                "are calibrated on"
            )
        if self.recorded[index] != print_:
            raise ValueError(
                f"{item_name}: changed between passes of the calibration (pass {self.passes} "
                f"read other data than pass 1); the {self.name} must not change while they "
                "are calibrated on"
            )

    def end_pass(self) -> None:
        """Close a pass that read every item: the first fixes their number, later ones match it."""
        if self.n_items is None:
            self.n_items = len(self.recorded)
        elif self._read != self.n_items:
            raise ValueError(
                f"{self.name}: pass {self.passes} of the calibration read {self._read} "
                f"{self.name}, pass 1 read {self.n_items}; the {self.name} must not change "
                "while they are calibrated on"
            )
