"""Keep freed host memory in the process for reuse (glibc's malloc on Linux).

Why: XLA:CPU allocates every output and temporary buffer of a call afresh with ``malloc`` and
frees it when the call (or its result) is done. glibc serves blocks above its mmap threshold
(dynamic, at most 32 MiB on 64-bit) with a fresh ``mmap`` and unmaps them on ``free``, and the
per-thread arenas of XLA's worker threads cannot hold a block much above that (their heaps are
64 MiB), so a call that makes a large array page-faults all of it in again (the kernel zeroes
each 4 KiB page), every time. A stacked batch of 32 objects at 64 channels has a 61 MB conv
output; its plain matmul took several times the flat batch's 27 MB one, which stays in a heap
(benchmarks/README.md, "The host allocator").

:func:`retain_host_memory` asks malloc (``mallopt``) to serve every block from the main heap
(no chunk ``mmap``, one arena for the threads that start later) and to keep what is freed (trim
threshold 2 GiB), so later calls reuse memory that is already mapped.

It is an opt-in for work dominated by a few large buffers (sparse convolutions of large or
stacked batches), not a default: all threads then share one malloc lock and one heap, and a
process that compiled a large program in it (the pose networks' training step, with an empty
compilation cache) trained markedly slower afterwards (README, Benchmarks). The process also
keeps its peak heap (up to 2 GiB more than it uses). It is process-wide and one-way, so the
library never does it on import; call it in the first lines of a script or notebook, before
the first JAX computation. The same settings without code, for any process:
``GLIBC_TUNABLES=glibc.malloc.mmap_max=0:glibc.malloc.arena_max=1:glibc.malloc.trim_threshold=2147483647``.
"""

from __future__ import annotations

import ctypes
import os
import sys
import warnings

__all__ = ["SYSTEM_MALLOC_ENV", "host_memory_policy", "retain_host_memory"]

#: ``SSCONV_JAX_SYSTEM_MALLOC=1`` makes :func:`retain_host_memory` leave malloc alone
SYSTEM_MALLOC_ENV = "SSCONV_JAX_SYSTEM_MALLOC"

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_M_ARENA_MAX = -8
#: freed memory at the top of the heap is given back only beyond this (mallopt takes an int)
TRIM_THRESHOLD = 2**31 - 1
#: the settings, in the order they are applied
SETTINGS = ((_M_MMAP_MAX, 0), (_M_ARENA_MAX, 1), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD))

_STATE = {"policy": "system"}


def _glibc():
    """The C library if it is glibc (has ``mallopt`` and ``gnu_get_libc_version``), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # noqa: B018 (only glibc has it)
        return libc if hasattr(libc, "mallopt") else None
    except (OSError, AttributeError):
        return None


def _jax_started() -> bool:
    """Whether JAX has started a backend (and with it XLA's threads, which have their own malloc
    arenas by now). Only looked at when jax is imported; False when that cannot be told."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
    except ImportError:
        return False
    return bool(getattr(xla_bridge, "_backends", None))


def retain_host_memory() -> bool:
    """Make malloc keep freed memory for reuse (module docstring); True if it is in effect.

    Call it before the first JAX computation of the process: XLA's threads take their malloc
    arenas when the backend starts, and later calls leave those arenas as they are (a
    RuntimeWarning says so; the rest still applies). False, and nothing changes, where the C
    library is not glibc or ``SSCONV_JAX_SYSTEM_MALLOC`` is set (to anything but "" or "0").
    Calling it again does nothing more.
    """
    if os.environ.get(SYSTEM_MALLOC_ENV, "") not in ("", "0"):
        return False
    if _STATE["policy"] == "retained":
        return True
    libc = _glibc()
    if libc is None:
        return False
    if _jax_started():
        warnings.warn("retain_host_memory: JAX has started already, so XLA's threads keep "
                      "their own malloc arenas and part of the gain is lost; call it before "
                      "the first JAX computation", RuntimeWarning, stacklevel=2)
    for param, value in SETTINGS:
        if libc.mallopt(ctypes.c_int(param), ctypes.c_int(value)) != 1:
            raise OSError(f"retain_host_memory: mallopt({param}, {value}) was refused")
    _STATE["policy"] = "retained"
    return True


def host_memory_policy() -> str:
    """"retained" once :func:`retain_host_memory` has taken effect in this process, else
    "system" (for benchmark records)."""
    return _STATE["policy"]
