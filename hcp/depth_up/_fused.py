"""A fused CPU kernel for PGC's traversal, written in C and built on first use.

The eager traversal (:func:`hcp.depth_up.voxel_grid._traverse`) makes about 30 passes of
torch operations over its crossing slots; this kernel makes one: for each piece it reads the
row's constants once and writes, for the piece's ``_PIECE`` slots, the flat voxel index and the
two ``erfc`` arguments ``u = offset + z * scale`` of the segment's start and end. The erfc, the
difference and the ``index_add_`` stay torch operations, so the grid comes out of the same
float operations in the same order as the eager path: bit for bit the same grid (the C code
is compiled with ``-ffp-contract=off``, so no multiply-add is fused, and IEEE arithmetic with
round-to-nearest is what both paths do).

The library is compiled with the system C compiler (``$CC``, else ``cc``) the first time it is
needed, into a cache directory (``$HCP_CACHE_DIR``, else ``$XDG_CACHE_HOME/hcp``, else
``~/.cache/hcp``), under a name that hashes the source, the compiler and the flags; later
processes load it from there (a compile takes about a second). Without a compiler, where the
cache cannot be written, or where anything else fails, :func:`load` returns None and PGC takes
the eager path; nothing is raised. torch's thread setting is read, never changed: the kernel
runs on ``torch.get_num_threads()`` Python threads (ctypes releases the GIL), each on its own
contiguous range of pieces.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import torch
from torch import Tensor

# Field numbers are those of hcp.depth_up.voxel_grid (_A .. _OFFSET, _BASE .. _OSTRIDE); the
# test of this module checks the two stay in step.
_SOURCE = r"""
#include <stdint.h>
#include <math.h>

#define HCP_BLOCK 128

/* One slot's arithmetic, operation for operation as the eager traversal does it (see
   _traverse in voxel_grid.py): every expression is one rounded IEEE operation, an fma where
   torch's addcmul is one, in the same order, so the results are bit-identical. Each block of
   pieces first copies its rows' constants into local arrays, so that the arithmetic runs as
   plain loops over contiguous arrays, which the compiler vectorizes. */
#define HCP_PGC_TRAVERSE(NAME, V, I, FMA, FMAI, RINT)                                      \
void NAME(const V *source, const V *table, int64_t stride, int64_t n_rays,                  \
          const I *index_table, const I *constants, const int64_t *first_slot,              \
          const int32_t *rows, int64_t n, int64_t piece, int64_t first_piece, int64_t lo,    \
          int64_t hi, I scratch, int32_t *restrict index_out, V *restrict u_out)            \
{                                                                                           \
    V f[23][HCP_BLOCK], first_j[HCP_BLOCK];                                                 \
    I g[4][HCP_BLOCK];                                                                      \
    for (int64_t block = lo; block < hi; block += HCP_BLOCK) {                              \
        const int64_t m = hi - block < HCP_BLOCK ? hi - block : HCP_BLOCK;                  \
        for (int64_t q = 0; q < m; ++q) {                                                   \
            const int64_t r = rows[block + q];                                              \
            const int64_t axis = (r >= n_rays) + (r >= 2 * n_rays);                         \
            const int64_t ray = r - axis * n_rays;                                          \
            const int64_t first = (axis == 2 ? 0 : axis + 1) * n_rays + ray;                \
            const int64_t second = (axis == 0 ? 2 : axis - 1) * n_rays + ray;               \
            for (int k = 0; k < 6; ++k) f[k][q] = table[k * stride + r];                    \
            for (int k = 0; k < 6; ++k) f[6 + k][q] = source[k * stride + first];           \
            for (int k = 0; k < 6; ++k) f[12 + k][q] = source[k * stride + second];         \
            f[18][q] = (V)constants[axis];                                                  \
            f[19][q] = (V)constants[3 + axis];                                              \
            for (int k = 20; k < 23; ++k) f[k][q] = table[k * stride + ray];                \
            g[0][q] = index_table[r];                                                       \
            g[1][q] = index_table[stride + r];                                              \
            g[2][q] = constants[6 + axis];                                                  \
            g[3][q] = constants[9 + axis];                                                  \
            first_j[q] = (V)((first_piece + block + q) * piece - first_slot[r]);            \
        }                                                                                   \
        for (int64_t c = 0; c < piece; ++c) {                                               \
            int32_t *restrict index_row = index_out + c * n + block;                        \
            V *restrict start_row = u_out + c * n + block;                                  \
            V *restrict end_row = u_out + (piece + c) * n + block;                          \
            for (int64_t q = 0; q < m; ++q) {                                               \
                const V j = first_j[q] + (V)c;                                              \
                const V z = (FMA(f[2][q], j, f[3][q]) - f[0][q]) * f[1][q];                 \
                V end = z + f[4][q];                                                        \
                I index = FMAI(g[1][q], (I)j, g[0][q]);                                     \
                V plane0 = RINT(FMA(f[6][q], z, f[9][q]));                                  \
                V plane1 = RINT(FMA(f[12][q], z, f[15][q]));                                \
                const V depth0 = (plane0 - f[9][q]) * f[10][q];                             \
                const V depth1 = (plane1 - f[15][q]) * f[16][q];                            \
                const V crossed0 = z - depth0 > f[18][q] ? (V)1 : (V)0;                     \
                const V crossed1 = z - depth1 > f[19][q] ? (V)1 : (V)0;                     \
                plane0 = FMA(f[11][q], crossed0, plane0);                                   \
                plane1 = FMA(f[17][q], crossed1, plane1);                                   \
                plane0 = plane0 > f[7][q] ? plane0 : f[7][q];                               \
                plane0 = plane0 < f[8][q] ? plane0 : f[8][q];                               \
                plane1 = plane1 > f[13][q] ? plane1 : f[13][q];                             \
                plane1 = plane1 < f[14][q] ? plane1 : f[14][q];                             \
                index = FMAI((I)plane0, g[2][q], index);                                    \
                index = FMAI((I)plane1, g[3][q], index);                                    \
                const V next0 = (plane0 - f[9][q]) * f[10][q];                              \
                const V next1 = (plane1 - f[15][q]) * f[16][q];                             \
                end = end < next0 ? end : next0;                                            \
                end = end < next1 ? end : next1;                                            \
                end = end < f[20][q] ? end : f[20][q];                                      \
                index = j >= f[5][q] ? scratch : index;                                     \
                index_row[q] = (int32_t)index;                                              \
                start_row[q] = FMA(z, f[21][q], f[22][q]);                                  \
                end_row[q] = FMA(end, f[21][q], f[22][q]);                                  \
            }                                                                               \
        }                                                                                   \
    }                                                                                       \
}

HCP_PGC_TRAVERSE(hcp_pgc_traverse_f32_f32, float, float, fmaf, fmaf, rintf)
HCP_PGC_TRAVERSE(hcp_pgc_traverse_f32_f64, float, double, fmaf, fma, rintf)
HCP_PGC_TRAVERSE(hcp_pgc_traverse_f64_f64, double, double, fma, fma, rint)

/* The rows of the pieces, and each row's first slot (the piece length times the number of
   pieces before it): what repeat_interleave and an exclusive cumsum give, in one pass. */
void hcp_pgc_pieces(const int32_t *pieces_per_row, int64_t m, int64_t piece,
                    int64_t *restrict first_slot, int32_t *restrict rows)
{
    int64_t at = 0;
    for (int64_t r = 0; r < m; ++r) {
        const int32_t count = pieces_per_row[r];
        first_slot[r] = at * piece;
        for (int32_t k = 0; k < count; ++k) rows[at + k] = (int32_t)r;
        at += count;
    }
}

int hcp_pgc_version(void) { return 5; }
"""

_FLAGS = ("-O3", "-shared", "-fPIC", "-ffp-contract=off", "-fno-fast-math")


def _flags() -> tuple[str, ...]:
    """The compile flags: hardware fma where torch itself runs AVX2 code (else libm's fma)."""
    if platform.machine().lower() in ("x86_64", "amd64") and (
            torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")):
        return (*_FLAGS, "-mavx2", "-mfma")
    return _FLAGS


_KINDS = {
    (torch.float32, torch.float32): "hcp_pgc_traverse_f32_f32",
    (torch.float32, torch.float64): "hcp_pgc_traverse_f32_f64",
    (torch.float64, torch.float64): "hcp_pgc_traverse_f64_f64",
}
_C_TYPES = {torch.float32: ctypes.c_float, torch.float64: ctypes.c_double}

#: Pieces below which a slice is not split across threads (thread start-up costs more).
_MIN_PIECES_PER_THREAD = 1 << 14

_lock = threading.Lock()
_loaded: dict[str, Kernel | None] = {}


def cache_dir() -> Path:
    """Where the compiled library is kept (see the module docstring)."""
    explicit = os.environ.get("HCP_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hcp"


def _compiler() -> str | None:
    name = os.environ.get("CC") or "cc"
    return shutil.which(name)


def _build(compiler: str, flags: tuple[str, ...], target: Path) -> None:
    """Compile the source into ``target`` (written under a temporary name, then renamed)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as work:
        source = Path(work) / "pgc_kernel.c"
        source.write_text(_SOURCE)
        output = Path(work) / target.name
        subprocess.run([compiler, *flags, str(source), "-o", str(output), "-lm"],
                       check=True, capture_output=True, timeout=120)
        os.replace(output, target)


class Kernel:
    """The loaded library: :meth:`traverse` fills a slice's voxel indices and erfc arguments."""

    def __init__(self, library: ctypes.CDLL) -> None:
        self._functions = {}
        for key, name in _KINDS.items():
            function = getattr(library, name)
            value, index = (_C_TYPES[dtype] for dtype in key)
            function.restype = None
            function.argtypes = [
                ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64,
                ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
                index, ctypes.c_void_p, ctypes.c_void_p,
            ]
            self._functions[key] = function
            del value
        self._pieces = library.hcp_pgc_pieces
        self._pieces.restype = None
        self._pieces.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64,
                                 ctypes.c_void_p, ctypes.c_void_p]

    def pieces(self, pieces_per_row: Tensor, piece: int, first_slot: Tensor,
               rows: Tensor) -> None:
        """Fill ``rows`` (int32, one entry per piece) and ``first_slot`` (int64, per row).

        ``rows`` must hold exactly ``pieces_per_row.sum()`` entries.
        """
        m = pieces_per_row.numel()
        if not (pieces_per_row.dtype == torch.int32 and pieces_per_row.is_contiguous()
                and first_slot.dtype == torch.int64 and first_slot.is_contiguous()
                and first_slot.numel() == m and rows.dtype == torch.int32
                and rows.is_contiguous() and pieces_per_row.device.type == "cpu"):
            raise ValueError("fused PGC kernel: unexpected tensor layout")
        self._pieces(pieces_per_row.data_ptr(), m, piece, first_slot.data_ptr(),
                     rows.data_ptr())

    def supports(self, dtype: torch.dtype, index_dtype: torch.dtype,
                 long_dtype: torch.dtype) -> bool:
        return (dtype, index_dtype) in self._functions and long_dtype == torch.int32

    def traverse(self, source: Tensor, table: Tensor, n_rays: int, index_table: Tensor,
                 constants: Tensor, first_slot: Tensor, rows: Tensor, first_piece: int,
                 scratch: int, index_out: Tensor, u_out: Tensor) -> None:
        """Fill ``index_out`` ``(P, n)`` and ``u_out`` ``(2, P, n)`` for the pieces ``rows``.

        The tensors are those of a plan of ``n_rays`` rays (``3 n_rays`` rows, axis-major):
        ``source`` ``(6, 3R)`` and ``table`` ``(≥ 23, 3R)`` in the value dtype,
        ``index_table`` ``(≥ 2, 3R)`` and ``constants`` ``(2, 2, 3)`` (tie thresholds and
        other-axis strides) in the index dtype, ``first_slot`` ``(3R,)`` int64, ``rows``
        ``(n,)`` int32, all contiguous in their last dimension and on the CPU. ``P`` is the
        piece length, ``first_piece`` the number of the first of these pieces in the plan.
        """
        function = self._functions[(table.dtype, index_table.dtype)]
        n = rows.numel()
        stride = table.stride(0)
        if not (table.stride(1) == 1 and source.stride() == (stride, 1)
                and index_table.stride() == (stride, 1) and table.shape[1] == 3 * n_rays
                and source.shape[0] >= 6 and table.shape[0] >= 23
                and index_table.shape[0] >= 2 and constants.shape == (2, 2, 3)
                and constants.is_contiguous() and constants.dtype == index_table.dtype
                and source.dtype == table.dtype
                and first_slot.dtype == torch.int64 and first_slot.is_contiguous()
                and rows.dtype == torch.int32 and rows.is_contiguous()
                and index_out.dim() == 2 and index_out.shape[1] == n
                and index_out.dtype == torch.int32
                and u_out.shape == (2, *index_out.shape) and u_out.dtype == table.dtype
                and index_out.is_contiguous() and u_out.is_contiguous()):
            raise ValueError("fused PGC kernel: unexpected tensor layout")
        pointers = (source.data_ptr(), table.data_ptr(), stride, n_rays,
                    index_table.data_ptr(), constants.data_ptr(), first_slot.data_ptr(),
                    rows.data_ptr(), n, index_out.shape[0], first_piece)
        tail = (scratch, index_out.data_ptr(), u_out.data_ptr())
        workers = max(1, min(torch.get_num_threads(), n // _MIN_PIECES_PER_THREAD))
        if workers == 1:
            function(*pointers, 0, n, *tail)
            return
        bounds = [n * k // workers for k in range(workers + 1)]
        threads = [threading.Thread(target=function,
                                    args=(*pointers, bounds[k], bounds[k + 1], *tail))
                   for k in range(1, workers)]
        for thread in threads:
            thread.start()
        try:
            function(*pointers, bounds[0], bounds[1], *tail)
        finally:
            for thread in threads:
                thread.join()


def load() -> Kernel | None:
    """The compiled kernel, building it on first use; None where that is not possible."""
    compiler = _compiler()
    if compiler is None:
        return None
    with _lock:
        if compiler in _loaded:
            return _loaded[compiler]
        kernel = None
        try:
            version = subprocess.run([compiler, "--version"], capture_output=True, text=True,
                                     timeout=30).stdout
            flags = _flags()
            key = hashlib.sha256("\0".join([_SOURCE, compiler, version, *flags,
                                            sys.platform]).encode()).hexdigest()[:16]
            target = cache_dir() / f"pgc_kernel_{key}.so"
            if not target.exists():
                _build(compiler, flags, target)
            library = ctypes.CDLL(str(target))
            if library.hcp_pgc_version() == 5:
                kernel = Kernel(library)
        except (OSError, subprocess.SubprocessError, AttributeError, ValueError):
            kernel = None
        _loaded[compiler] = kernel
        return kernel
