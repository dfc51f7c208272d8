"""glibc's allocator for a process that simulates: one arena for every thread.

Imports nothing but the standard library, so that a command or a script can call it
before NumPy and JAX start (``import workbench`` starts JAX's backend, whose threads
take their arenas then).
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["M_ARENA_MAX", "one_malloc_arena"]

M_ARENA_MAX = -8  # glibc's mallopt parameter (malloc.h)


def one_malloc_arena() -> bool:
    """Let every thread that first allocates after this call share glibc's main arena
    (``mallopt(M_ARENA_MAX, 1)``, as ``MALLOC_ARENA_MAX=1`` in the environment).

    A thread other than the main one otherwise allocates from an arena of its own, whose
    heaps are at most 64 MB: a larger block (the outputs of a chunk of a sweep, 180 MB
    for 256 quarter-car runs of 20 s) is mapped for it alone and unmapped when it is
    freed, whatever :func:`workbench.batch.keep_freed_memory` sets, so each chunk faulted
    its pages in afresh (about 2.4 s of system time in a 4096-cell sweep,
    docs/scaling.md). On the main arena freed blocks stay mapped and are reused.

    Threads that have an arena keep it: call this before JAX's backend starts (before
    ``import workbench``, which starts it); the simulating ``workbench`` commands do.
    The numbers of a run do not depend on it.

    Returns
    -------
    bool
        Whether glibc took the setting (``False`` off glibc: nothing changed).
    """
    # Loaded as workbench.batch.keep_freed_memory loads it: this module may not import
    # workbench (importing it starts the backend), and workbench imports nothing of here.
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_ARENA_MAX, 1))
