"""agents/runtime/heap.py: glibc's malloc thresholds, raised for the vehicles and put back."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from vogs_cp.agents.runtime import heap


def _is_glibc() -> bool:
    return platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not _is_glibc(), reason="mallopt is glibc's")
def test_thresholds_are_taken_by_glibc_and_a_large_block_is_reused():
    # In a fresh process, so this one's allocator keeps its own adaptive thresholds.
    code = (
        "import ctypes; from vogs_cp.agents.runtime.heap import retain_freed_memory as r\n"
        "assert r(), 'mallopt refused'\n"
        "libc = ctypes.CDLL('libc.so.6'); libc.malloc.restype = ctypes.c_void_p\n"
        "libc.free.argtypes = [ctypes.c_void_p]\n"
        "a = libc.malloc(4 << 20); libc.free(a); b = libc.malloc(4 << 20)\n"
        "print(a == b)\n"  # both from the heap: glibc's default maps the first one and unmaps it when freed
        "assert r(False) and r()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "True"


def test_without_glibc_nothing_changes(monkeypatch):
    monkeypatch.setattr(heap, "_mallopt", lambda: None)
    assert heap.retain_freed_memory() is False
    assert heap.retain_freed_memory(False) is False


def test_the_thresholds_stay_within_glibc_limits():
    # glibc refuses an mmap threshold above 32 MB on 64-bit builds (HEAP_MAX_SIZE / 2)
    assert heap.GLIBC_DEFAULT_BYTES < heap.RETAIN_BYTES <= 32 * 1024 * 1024
