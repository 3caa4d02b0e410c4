"""Writing files so that nothing is left half-written, and the study's tables and figures.

Every artefact is written under a temporary name in its own directory, then renamed over the target
(`os.replace` is atomic on one file system): a killed process leaves the old file or none, never a
truncated one.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pandas as pd


@contextmanager
def atomic_path(path: str | os.PathLike, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary sibling of `path` to write to; renamed over `path` when the block ends without an
    error, removed otherwise. `keep_suffix`: the temporary name ends with `path`'s suffix, for writers
    that choose the format by it (numpy's savez, matplotlib, video encoders). Without it the name ends
    in `.tmp-<pid>`, so that a directory listing by suffix (`*.hdf5`) never sees a write in progress;
    the process id keeps concurrent writers of the same file apart."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pid = os.getpid()
    tmp = path.with_name(f".{path.stem}.tmp-{pid}{path.suffix}" if keep_suffix else f"{path.name}.tmp-{pid}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: str | os.PathLike, value, indent: int | None = None) -> Path:
    return write_text(path, json.dumps(value, indent=indent))


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The records of a JSON-lines file (a training log), blank lines skipped."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line]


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
