"""Keep freed memory in the process instead of handing it back to the kernel each frame (glibc only).

glibc's malloc serves every block of 128 kB or more with its own mmap and unmaps it when freed, and
trims the top of its heap past 128 kB of free space. A vehicle allocates the same large blocks every
frame (the encoder's [6400, 128] activations, the 5 MB splat accumulator), so each frame faulted in
fresh zeroed pages for all of them: the shipped encoder alone took 82.1 ms a frame that way against
69.2 with the blocks kept (`bench/model.py --heap-rounds 3`, one thread). Raising both thresholds to 32 MB (glibc's
largest mmap threshold) keeps those blocks in the heap for the next frame; a process's resident memory
then stays at its peak instead of falling between frames.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h)
RETAIN_BYTES = 32 * 1024 * 1024
GLIBC_DEFAULT_BYTES = 128 * 1024


@functools.cache
def _mallopt():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        return libc.mallopt if hasattr(libc, "gnu_get_libc_version") else None
    except OSError:
        return None


def retain_freed_memory(retain: bool = True) -> bool:
    """Keep freed blocks of up to RETAIN_BYTES in the heap (retain) or give them back at once as glibc
    does by default (not retain; its thresholds then stay fixed instead of adapting). Returns whether
    the C library took it: False off glibc, where nothing changes."""
    mallopt = _mallopt()
    if mallopt is None:
        return False
    size = RETAIN_BYTES if retain else GLIBC_DEFAULT_BYTES
    return bool(mallopt(M_MMAP_THRESHOLD, size)) and bool(mallopt(M_TRIM_THRESHOLD, size))
