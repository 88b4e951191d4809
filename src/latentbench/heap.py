"""The process's C heap: keep freed memory for reuse (glibc's malloc tuning; no torch import,
so the command line sets it before anything heavy is loaded)."""

from __future__ import annotations

import ctypes
import functools

__all__ = ["keep_freed_memory", "release_freed_memory"]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
_MMAP_THRESHOLD = 256 << 20
_TRIM_THRESHOLD = 1 << 30


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """The C library, if it has glibc's malloc tuning (mallopt, malloc_trim); else None."""
    try:
        libc = ctypes.CDLL(None)  # the process's own symbols: the C library it runs on
        libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    except (OSError, AttributeError, TypeError):
        return None
    return libc


def keep_freed_memory() -> bool:
    """Let the C heap keep freed memory for reuse (glibc; elsewhere nothing), process-wide.

    torch's CPU tensors come from malloc, and glibc hands a block of more than 128 KiB back to
    the kernel when it is freed (mmap), or trims the heap's top; the next tensor of that size
    then page-faults its memory in afresh, and with the batches of a training step or a render
    being freed and allocated again at every step, the faults cost more than some of the
    arithmetic. Serving blocks up to 256 MiB from the heap and trimming only beyond 1 GiB free
    keeps them: measured by bench/heap.py (child processes of each setting, alternated), the
    autoencoder's joint steps run 1.15x faster, its reconstruction steps 1.02x, and rendering
    (whose batches are already sized to stay clear of it) 1.01-1.03x. The arithmetic is
    unchanged; the price is that a process keeps its peak heap (up to 1 GiB more than it uses)
    until `release_freed_memory` or its exit. Returns whether the C library took both settings
    (False without glibc's mallopt).
    """
    libc = _libc()
    if libc is None:
        return False
    took = [
        libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD),
        libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD),
    ]
    return all(took)


def release_freed_memory() -> None:
    """Hand the heap's free memory back to the kernel now (glibc's malloc_trim; elsewhere
    nothing): the harness does it before each run, so that a run's peak resident memory is
    not its predecessor's kept heap."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
