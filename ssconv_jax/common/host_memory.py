"""Host memory for XLA:CPU's large buffers (glibc's malloc on Linux): fault it in by huge pages
(:func:`restart_with_hugepages`), or keep it for reuse (:func:`retain_host_memory`).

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

Transparent huge pages instead (the default of the ``ssconv-jax`` command and the benchmark
scripts): with the kernel's THP mode "madvise" (the usual default), glibc >= 2.35 asks for huge
pages on the memory it maps when started with ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``. The
large blocks still come and go with every call, but are faulted in 2 MiB at a time instead of
4 KiB, and the arenas and locks stay as they are.
It is a start-up setting, so :func:`restart_with_hugepages` re-executes an entry point with it
(a library must not restart its host process: in a notebook, start Jupyter with the variable
set). ``SSCONV_JAX_SYSTEM_MALLOC=1`` turns both off.
"""

from __future__ import annotations

import ctypes
import os
import sys
import warnings

__all__ = ["HUGEPAGE_TUNABLE", "SYSTEM_MALLOC_ENV", "host_memory_policy", "hugepages_available",
           "hugepages_requested", "restart_with_hugepages", "retain_host_memory", "thp_mode"]

#: ``SSCONV_JAX_SYSTEM_MALLOC=1`` makes :func:`retain_host_memory` and
#: :func:`restart_with_hugepages` leave malloc alone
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

#: The glibc tunable (glibc >= 2.35) that makes malloc madvise its mapped memory for huge pages
HUGEPAGE_TUNABLE = "glibc.malloc.hugetlb=1"
HUGEPAGE_MIN_GLIBC = (2, 35)
#: Where the kernel says its transparent-huge-page mode: "always [madvise] never"
THP_ENABLED = "/sys/kernel/mm/transparent_hugepage/enabled"
_RESTARTED = "SSCONV_JAX_HUGEPAGES_RESTARTED"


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


def _glibc_version(libc) -> tuple[int, int]:
    libc.gnu_get_libc_version.restype = ctypes.c_char_p
    major, minor = libc.gnu_get_libc_version().decode().split(".")[:2]
    return int(major), int(minor)


def _opted_out() -> bool:
    return os.environ.get(SYSTEM_MALLOC_ENV, "") not in ("", "0")


def thp_mode(path: str = THP_ENABLED) -> str | None:
    """The kernel's transparent-huge-page mode ("always", "madvise" or "never"; the bracketed
    word of ``path``), None where it cannot be read (not Linux, no THP)."""
    try:
        with open(path) as f:
            words = f.read().split()
    except OSError:
        return None
    return next((w[1:-1] for w in words if w.startswith("[") and w.endswith("]")), None)


def hugepages_requested(tunables: str | None = None) -> bool:
    """Whether ``tunables`` (default: this process's ``GLIBC_TUNABLES``, which glibc read when it
    started unless changed since) set ``glibc.malloc.hugetlb`` to 1 (the last setting counts, as
    in glibc)."""
    tunables = os.environ.get("GLIBC_TUNABLES", "") if tunables is None else tunables
    values = [kv.split("=", 1)[1] for kv in tunables.split(":")
              if kv.startswith("glibc.malloc.hugetlb=")]
    return bool(values) and values[-1] == "1"


def hugepages_available() -> bool:
    """Whether :data:`HUGEPAGE_TUNABLE` would change anything here: glibc >= 2.35 and the
    kernel's THP mode "madvise" ("always" gives large blocks huge pages anyway, "never" none)."""
    libc = _glibc()
    return libc is not None and _glibc_version(libc) >= HUGEPAGE_MIN_GLIBC and thp_mode() == "madvise"


def restart_with_hugepages() -> None:
    """Re-execute this process with ``GLIBC_TUNABLES`` extended by :data:`HUGEPAGE_TUNABLE`
    (module docstring), the same interpreter and command line (``sys.orig_argv``); returns
    without doing anything where that does not apply: the setting is there already (the
    restarted process), ``SSCONV_JAX_SYSTEM_MALLOC`` is set, it would change nothing
    (:func:`hugepages_available`), or jax is imported already (a process that may have computed
    something is not restarted).

    For the first lines of an entry point (the ``ssconv-jax`` command, a benchmark script),
    before anything reads stdin or starts a thread: never for a library import.
    """
    if (_opted_out() or hugepages_requested() or "jax" in sys.modules
            or os.environ.get(_RESTARTED) or not hugepages_available()):
        return
    old = os.environ.get("GLIBC_TUNABLES", "")
    env = dict(os.environ, GLIBC_TUNABLES=f"{old}:{HUGEPAGE_TUNABLE}" if old else HUGEPAGE_TUNABLE,
               **{_RESTARTED: "1"})  # once, even if something drops the tunable on the way
    sys.stdout.flush()
    sys.stderr.flush()
    # argv[0] = the interpreter's path, so that the new process finds the same environment
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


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
    if _opted_out():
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
    "hugepages" if it started with :data:`HUGEPAGE_TUNABLE` (see :func:`hugepages_requested`),
    else "system" (for benchmark records)."""
    if _STATE["policy"] == "retained":
        return "retained"
    return "hugepages" if hugepages_requested() else "system"
