"""Worker processes that die with the process that started them, so that a killed run leaves none running.

A pool's workers outlive a parent that is SIGKILLed: the kernel does not end children with their parent.
A notebook's kernel, which `make` cannot reach when it is killed (the kernel runs in a session of its own),
ends itself once papermill is gone, but its training workers would go on writing into the runs tree, beside
the rerun. Every pool is therefore started with `die_with_parent()`'s initializer: on Linux the kernel
sends the worker SIGKILL when its parent exits (prctl PR_SET_PDEATHSIG); elsewhere nothing changes.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from typing import Callable

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(initializer: Callable | None = None, initargs: tuple = ()) -> dict:
    """The `initializer` and `initargs` of a `multiprocessing` pool or a `ProcessPoolExecutor` whose workers
    die with this process, after running `initializer(*initargs)` if one is given."""
    return {"initializer": _start, "initargs": (os.getpid(), initializer, initargs)}


def _start(parent: int, initializer: Callable | None, initargs: tuple) -> None:
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:  # the parent died before the request took effect
            os.kill(os.getpid(), signal.SIGKILL)
    if initializer is not None:
        initializer(*initargs)
