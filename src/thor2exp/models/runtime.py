"""Process settings for training that change speed, never values.

:func:`keep_freed_memory` tells glibc's allocator to keep large freed blocks in the process instead of
returning them to the kernel. A training step of a model group allocates its gradients afresh (autograd's
default, ``zero_grad(set_to_none=True)``): for an M2 L = 1..6 group that is ~80 MB per step, which glibc serves
with ``mmap`` and returns with ``munmap`` by default, so every step page-faults (and the kernel zeroes) those pages
again. With the blocks kept, a step of that group measured 112 -> 90 ms of CPU (backward 60 -> 39 ms, the freeing
5 -> 0.4 ms; benchmarks/bench_train.py). The arithmetic is unchanged: the same kernels run on the same values (the
tensors stay 64-byte aligned, PyTorch's CPU allocator asks for that), so the weights are bit for bit the same
(tests/test_models_app.py). Resident memory stays at its peak instead of shrinking between steps.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

# glibc <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: glibc's largest accepted mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX = 4 * 1024 * 1024 * sizeof(long)).
_MMAP_THRESHOLD_MAX = 32 * 2 ** 20


def keep_freed_memory() -> bool:
    """Raise glibc's mmap threshold to its maximum (32 MiB) and stop heap trimming, for this process.

    Returns True when the settings were applied (Linux with glibc), False elsewhere (a no-op there)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX) == 1
    # the trim threshold is an int: its largest value keeps the heap's top instead of giving it back
    ok = (mallopt(_M_TRIM_THRESHOLD, 2 ** 31 - 1) == 1) and ok
    return bool(ok)
