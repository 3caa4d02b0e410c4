"""Writing files so that nothing is left half-written, and the study's tables and figures.

Every artefact is written under a temporary name in its own directory, then renamed over the target
(`os.replace` is atomic on one file system): a killed process leaves the old file or none, never a
truncated one. What it leaves is its temporary, which the next run reclaims: every writer sweeps a
directory of dead writers' temporaries before its first write there (`reclaim_temporaries`), and every
entry point sweeps its runs tree when it starts, so a rerun that writes nothing still leaves nothing.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pandas as pd

# A temporary's name carries its writer's process id: `<name>.tmp-<pid>`, or `.<stem>.tmp-<pid><suffix>`
# for a writer that needs the suffix.
TEMPORARY = re.compile(r"\.tmp-(?P<pid>\d+)(\.\w+)?$")
_active: set[Path] = set()  # the temporaries this process is writing now
_lock = threading.Lock()
log = logging.getLogger(__name__)


@contextmanager
def temporary_sibling(path: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary name beside `path` (for a file or a directory), this process's own while the block
    runs, and removed with whatever is left at it when the block ends. The directory's temporaries that a
    dead writer left are reclaimed first. `keep_suffix`: the name ends with `path`'s suffix, for writers
    that choose the format by it (numpy's savez, matplotlib, video encoders). Without it the name ends in
    `.tmp-<pid>`, so that a directory listing by suffix (`*.hdf5`) never sees a write in progress; the
    process id keeps concurrent writers of the same file apart and tells a dead writer's leftovers."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    reclaim_temporaries(path.parent)
    pid = os.getpid()
    tmp = path.with_name(f".{path.stem}.tmp-{pid}{path.suffix}" if keep_suffix else f"{path.name}.tmp-{pid}")
    with _lock:
        _active.add(tmp)
    try:
        yield tmp
    finally:
        _remove(tmp)
        with _lock:
            _active.discard(tmp)


@contextmanager
def atomic_path(path: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary sibling of `path` to write to (`temporary_sibling`); renamed over `path` when the block
    ends without an error, removed otherwise. A killed process leaves the old file or none, never a
    truncated one, and its temporary is reclaimed by the next writer in the directory."""
    with temporary_sibling(path, keep_suffix) as tmp:
        yield tmp
        os.replace(tmp, path)


def reclaim_temporaries(directory: str | os.PathLike, recursive: bool = False) -> int:
    """Remove the temporaries (files or directories) under `directory` whose writer is dead, with one log
    line; a live writer's are kept (another process whose id exists, or this one's while it writes). The
    walk does not follow links, so linked data (a MoCapAct release) is never touched. Returns how many."""
    directory = Path(directory)
    removed = 0
    for parent, dirs, files in os.walk(directory) if directory.is_dir() else ():
        for name in [*files, *dirs]:
            match = TEMPORARY.search(name)
            if match and not _writer_alive(Path(parent) / name, int(match["pid"])):
                removed += _remove(Path(parent) / name)
        dirs[:] = [d for d in dirs if recursive and not TEMPORARY.search(d)]
    if removed:
        log.warning(f"removed {removed} temporar{'y' if removed == 1 else 'ies'} left by a killed run in {directory}")
    return removed


def _writer_alive(tmp: Path, pid: int) -> bool:
    if pid == os.getpid():  # ours only while we write it: else a dead process that had our id left it
        with _lock:
            return tmp in _active
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _remove(path: Path) -> int:
    """Remove a file or a directory tree, if it (still) exists: another process may reclaim it too."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
        return int(not path.exists())
    try:
        path.unlink()
    except FileNotFoundError:
        return 0
    return 1


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: str | os.PathLike, value, indent: int | None = None) -> Path:
    return write_text(path, json.dumps(value, indent=indent))


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The records of a JSON-lines file (a training log, appended a line at a time), blank lines skipped, and
    a last line without its newline too: a write in progress, or one that a kill cut short."""
    lines = Path(path).read_text().splitlines(keepends=True)
    return [json.loads(line) for line in lines if line.endswith("\n") and line.strip()]


def save_table(df: pd.DataFrame, directory: str | os.PathLike, name: str, caption: str) -> list[Path]:
    """`name`.md (caption above the table), `name`.csv and `name`.tex in `directory`."""
    directory = Path(directory)
    texts = {
        ".md": f"{caption}\n\n{df.to_markdown(index=False, floatfmt='.3g')}\n",
        ".csv": df.to_csv(index=False),
        ".tex": df.to_latex(index=False, float_format="%.3g", caption=caption, label=f"tab:{name}"),
    }
    return [write_text(directory / f"{name}{suffix}", text) for suffix, text in texts.items()]


def save_figure(fig, directory: str | os.PathLike, name: str) -> list[Path]:
    """`name`.png and `name`.pdf in `directory` (the PDF without a creation date: same figure, same
    bytes); closes the figure."""
    import matplotlib.pyplot as plt  # noqa: PLC0415 (matplotlib only where a figure is made)

    out = []
    for suffix in (".png", ".pdf"):
        path = Path(directory) / f"{name}{suffix}"
        with atomic_path(path, keep_suffix=True) as tmp:
            metadata = {"CreationDate": None} if suffix == ".pdf" else None
            fig.savefig(tmp, dpi=150, bbox_inches="tight", metadata=metadata)
        out.append(path)
    plt.close(fig)
    return out
