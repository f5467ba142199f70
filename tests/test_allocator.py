"""jaxcal.allocator: a large block freed and allocated again comes back without new pages."""

import os
import subprocess
import sys

import pytest

from jaxcal import allocator

# Allocates 64 MiB (above glibc's largest default mmap threshold, 32 MiB) from a second thread,
# as XLA's workers do, touches every page, frees it, and counts the page faults of doing that
# once more.
_PROBE = """
import ctypes, resource, sys, threading
import jaxcal.allocator
if sys.argv[1] == "tune":
    jaxcal.allocator.tune()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
SIZE = 64 << 20
def cycle():
    block = libc.malloc(SIZE)
    ctypes.memset(block, 1, SIZE)
    libc.free(block)
faults = []
def worker():
    cycle()
    before = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
    cycle()
    faults.append(resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before)
thread = threading.Thread(target=worker)
thread.start()
thread.join()
print(faults[0])
"""
_PAGES = (64 << 20) // os.sysconf("SC_PAGE_SIZE")


def _faults_of_second_cycle(opt_out: str, tune: bool = True) -> int:
    env = {**os.environ, allocator.OPT_OUT_VARIABLE: opt_out}
    result = subprocess.run(
        [sys.executable, "-c", _PROBE, "tune" if tune else "import"],
        env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    return int(result.stdout.strip())


@pytest.mark.skipif(not allocator.applies(), reason="glibc's mallopt on Linux only")
def test_tuned_heap_keeps_a_freed_large_block_and_default_heap_maps_it_again():
    assert _faults_of_second_cycle("1") < _PAGES // 100
    assert _faults_of_second_cycle("0") > _PAGES // 2
    # Importing jaxcal alone leaves the heap as it was.
    assert _faults_of_second_cycle("1", tune=False) > _PAGES // 2


def test_opt_out_changes_nothing(monkeypatch):
    monkeypatch.setenv(allocator.OPT_OUT_VARIABLE, "0")
    assert not allocator.applies()
    assert allocator.tune() is False
