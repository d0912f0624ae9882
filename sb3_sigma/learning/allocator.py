"""Keep the memory a training step frees in the process, for the next step to reuse.

A seed-batched gradient step allocates and frees tens of megabytes of temporaries every time
(dense minibatches of sigma: 26 MB for 50 seeds at Dec-Tiger h = 3; the first layer's touched
rows, their gradients and RMSprop's square averages on the sparse path). With its default
settings, glibc's ``malloc`` hands blocks that large back to the kernel when they are freed (they
are above its mmap threshold, or they leave the top of the heap above its trim threshold), so the
next step faults every page in again. Measured on 2 cores of an AMD EPYC: the 50-seed process
of Table 6.1's small sigma-DQN took 40,000 page faults a second and spent a third of its CPU time
in the kernel; a large-net sparse TD step of 50 seeds took 5,600-6,700 faults. Raising both
thresholds (``mallopt``) keeps that memory in the process: no faults, and the same numbers (only
where the memory comes from changes).
"""

from __future__ import annotations

import ctypes

#: glibc's ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: blocks up to this size come from the heap, not from their own mapping
MMAP_THRESHOLD = 256 * 2**20
#: the heap gives memory back to the kernel only when this much is free at its top
TRIM_THRESHOLD = 2**30


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (see the module docstring).

    :return: whether they were set: false where the C library is not glibc (nothing changes).
    """
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    set_mmap = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    set_trim = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    return bool(set_mmap and set_trim)
