"""The C allocator's settings for XLA's CPU buffers.

XLA's CPU runtime takes each program's buffers from the C heap at every call and frees them
after it. glibc's ``malloc`` serves a block above its mmap threshold (128 KiB, growing with use
to at most 32 MiB) with a fresh ``mmap``, and serves threads beyond the first from arenas of
their own whose heaps are capped at 64 MiB, so large blocks from XLA's worker threads are mapped
afresh too. Every large buffer of every training step then arrives as new pages from the kernel,
one page fault per 4 KiB, and the freed ones go back at once. On the 2-core x86 machine:

- Winograd's input transform of a 16x16x48x256 batch (50 MB written) took 40-90 ms a call, 10-16
  ms with the settings below;
- ``benchmarks/bench_train.py --sizes 128x384`` (variant ``jaxcal``): the ResNet-34 training
  step ran 4.5 -> 5.8 img/s (+29 %), PyTorch's in the same process 4.5 -> 5.6 (+26 %); the
  process spent 3.6 s in the kernel instead of 13.7.

:func:`tune` therefore puts every thread on the main arena, raises the mmap threshold to the
most ``mallopt`` takes (2 GiB; larger blocks still map) and keeps freed memory in the process
instead of trimming it: the heap stays at its peak, which a training process reaches again at
its next step anyway. The command lines (``python -m jaxcal.*``) and the benchmarks call it
before their first computation; a library user calls it the same way, explicitly (importing
jaxcal changes nothing); threads that already allocated keep the arena they had. It is glibc's
and Linux's alone; elsewhere, or with ``JAXCAL_TUNE_MALLOC=0`` in the environment, nothing
changes.
"""

from __future__ import annotations

import ctypes
import os
import sys

OPT_OUT_VARIABLE = "JAXCAL_TUNE_MALLOC"
# glibc's mallopt parameters (malloc.h).
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8
# mallopt's value is a C int.
_INT_MAX = 2**31 - 1
SETTINGS = {M_ARENA_MAX: 1, M_MMAP_THRESHOLD: _INT_MAX, M_TRIM_THRESHOLD: _INT_MAX}


def applies() -> bool:
    """Whether :func:`tune` changes anything here: Linux with glibc, and not opted out."""
    return os.environ.get(OPT_OUT_VARIABLE, "1") != "0" and sys.platform == "linux" and _glibc()


def _glibc() -> bool:
    try:
        return os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (ValueError, OSError):  # no such name: another C library
        return False


def tune() -> bool:
    """Apply :data:`SETTINGS` through glibc's ``mallopt``; whether all of them took."""
    if not applies():
        return False
    mallopt = ctypes.CDLL(None).mallopt
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return all(mallopt(parameter, value) == 1 for parameter, value in SETTINGS.items())
