"""agents/runtime/heap.py: glibc's malloc thresholds, raised for the vehicles and put back."""

from __future__ import annotations

import json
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


# A fresh process (this one's allocator keeps its own thresholds) that prints a JSON list of ``mapped(n)``:
# whether glibc served a block of n bytes with an mmap of its own (bit 1, IS_MMAPPED, of the chunk's size word)
_PROBE = (
    "import ctypes, json\n"
    "from vogs_cp.agents.runtime.heap import RETAIN_BYTES, retain_freed_memory\n"
    "libc = ctypes.CDLL('libc.so.6'); libc.malloc.restype = ctypes.c_void_p\n"
    "libc.malloc.argtypes = [ctypes.c_size_t]; libc.free.argtypes = [ctypes.c_void_p]\n"
    "MB = 1 << 20\n"
    "def mapped(n):\n"
    "    p = libc.malloc(n)\n"
    "    bit = ctypes.c_size_t.from_address(p - ctypes.sizeof(ctypes.c_size_t)).value & 2\n"
    "    libc.free(p)\n"
    "    return bool(bit)\n"
)


def _probe(code: str) -> list[bool]:
    out = subprocess.run([sys.executable, "-c", _PROBE + code], capture_output=True, text=True, timeout=60, check=True)
    return json.loads(out.stdout)


@pytest.mark.skipif(not _is_glibc(), reason="mallopt is glibc's")
def test_blocks_up_to_the_retained_size_come_from_the_heap_and_the_default_comes_back():
    # glibc's default: an 8 MB block is mapped, and freeing it raises the threshold, so a 4 MB one is not
    assert _probe("print(json.dumps([mapped(8 * MB), mapped(4 * MB)]))") == [True, False]
    # retained: blocks up to RETAIN_BYTES (glibc's largest threshold, which it takes) come from the heap
    assert _probe("assert retain_freed_memory()\n"
                  "print(json.dumps([mapped(RETAIN_BYTES - MB), mapped(RETAIN_BYTES + MB)]))") == [False, True]
    # put back: glibc's default threshold, fixed: every large block is mapped, however large the last one was
    assert _probe("assert retain_freed_memory() and retain_freed_memory(False)\n"
                  "print(json.dumps([mapped(8 * MB), mapped(4 * MB), mapped(64 << 10)]))") == [True, True, False]
