"""A test fixture: on PYTHONPATH, SIGKILLs its process group (the run and every worker) at the Nth rename of a
temporary named like HMG_KILL_AT (a glob), the moment a temporary exists, fully written. Every interpreter the
run starts, spawned workers included, loads it; HMG_KILL_COUNTER is the file that counts renames across them.
HMG_KILL_GROUP names another process group to kill (a `make` whose notebook kernels run in sessions of their own)."""

import fnmatch
import os
import signal

PATTERN = os.environ.get("HMG_KILL_AT")


def _armed(rename):
    def wrapper(src, dst, *args, **kwargs):
        if fnmatch.fnmatch(os.path.basename(os.fspath(src)), PATTERN):
            fd = os.open(os.environ["HMG_KILL_COUNTER"], os.O_WRONLY | os.O_APPEND | os.O_CREAT)
            os.write(fd, b"x")
            os.close(fd)
            if os.path.getsize(os.environ["HMG_KILL_COUNTER"]) >= int(os.environ.get("HMG_KILL_NTH", "1")):
                os.killpg(int(os.environ.get("HMG_KILL_GROUP", os.getpgrp())), signal.SIGKILL)
                os.kill(os.getpid(), signal.SIGKILL)  # this process too, where it is in another group
        return rename(src, dst, *args, **kwargs)

    return wrapper


if PATTERN:
    os.replace, os.rename = _armed(os.replace), _armed(os.rename)
