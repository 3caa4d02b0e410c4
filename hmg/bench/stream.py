"""Window-cache build throughput and memory (`python -m hmg bench-stream DIR ... [--workers N ...]`).

Each build runs in a fresh process, so its peak RSS is the build's alone: a new cache of the directory in
a temporary folder, timed by the build itself (`meta.json`'s `seconds`, from listing the files to the
rename). The page cache cannot be dropped without root; `evict` asks the kernel to drop the clip files'
pages before each build (posix_fadvise DONTNEED, which it honours for pages not in use), so that the build
reads the disk (a virtual disk may still be cached by its host). Otherwise each row notes whether the clip
files fit in the memory available before the build (then a repeat reads them from memory, not the disk).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import resource
import tempfile
from pathlib import Path

from hmg.mocapact.cache import build_cache
from hmg.mocapact.dataset import clip_files

MB = 1 << 20


def _meminfo(field: str) -> int:
    """A field of /proc/meminfo in bytes."""
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) * 1024
    raise KeyError(field)


def _vm(field: str) -> int:
    """A field of this process's /proc/self/status (VmRSS, VmHWM) in bytes."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) * 1024
    raise KeyError(field)


def _build(conn, data_dir: str, tmp: str | None, workers: int) -> None:
    """In a fresh process: build a cache of `data_dir` and send back its throughput and peak RSS, or the error."""
    try:
        start_rss = _vm("VmRSS")
        with tempfile.TemporaryDirectory(prefix="hmg-bench-stream-", dir=tmp) as cache:
            meta = json.loads((build_cache(data_dir, cache, progress=False, workers=workers) / "meta.json").read_text())
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
        conn.send(
            {
                "input_bytes": meta["input_bytes"],
                "seconds": meta["seconds"],
                "workers": meta["workers"],
                "start_rss_mb": round(start_rss / MB, 1),
                "peak_rss_mb": round(_vm("VmHWM") / MB, 1),
                # the largest worker (ru_maxrss, in kB); none with one worker (importing h5py starts a child)
                "worker_peak_rss_mb": round(children.ru_maxrss * 1024 / MB, 1) if meta["workers"] > 1 else None,
            }
        )
    except Exception as e:  # the parent raises it
        conn.send(e)
    finally:
        conn.close()


def _build_in_child(data_dir: str, tmp: str | None, workers: int) -> dict:
    """`_build` in a fresh interpreter (spawned, not forked), so that its peak RSS is the build's alone."""
    ctx = mp.get_context("spawn")
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_build, args=(send, data_dir, tmp, workers))
    child.start()
    send.close()
    try:
        result = receive.recv()
    except EOFError:
        result = RuntimeError(f"{data_dir}: the cache build ended without a result")
    child.join()
    if isinstance(result, Exception):
        raise result
    return result


def evict(paths: list[Path]) -> None:
    """Ask the kernel to drop the files' pages from the page cache."""
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def bench_stream(
    dirs: list[str | Path], workers: list[int], tmp: str | Path | None = None, evicted: bool = False
) -> list[dict]:
    """One row per directory and worker count: input GB (the HDF5 values read), wall s, GB/s, peak RSS of
    the building process and of its largest worker, and whether the input may have been page-cached
    (`evicted`: its pages dropped before each build)."""
    files = {str(d): clip_files(d) for d in dirs}  # bad input fails before the first build
    rows = []
    for data_dir, paths in files.items():
        file_bytes = sum(p.stat().st_size for p in paths)
        for n in dict.fromkeys(min(n, len(paths)) for n in workers):  # a build has at most one worker a file
            if evicted:
                evict(paths)
            available = _meminfo("MemAvailable")
            row = _build_in_child(data_dir, None if tmp is None else str(tmp), n)
            if evicted:
                page_cache = "evicted before the build (posix_fadvise)"
            elif file_bytes <= available:
                page_cache = "may be cached (files fit in available memory)"
            else:
                page_cache = "partly cached at most (files exceed available memory)"
            rows.append(
                {
                    "dir": data_dir,
                    **row,
                    "input_gb": round(row["input_bytes"] / 1e9, 3),
                    "gb_per_s": round(row["input_bytes"] / 1e9 / max(row["seconds"], 1e-9), 3),
                    "file_gb": round(file_bytes / 1e9, 3),
                    "available_gb": round(available / 1e9, 3),
                    "page_cache": page_cache,
                }
            )
    return rows


def markdown(rows: list[dict]) -> str:
    """The rows as a markdown table."""
    head = "| directory | input GB | wall s | GB/s | workers | peak RSS MB (start) | worker peak RSS MB | input |"
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        worker = "–" if r["worker_peak_rss_mb"] is None else f"{r['worker_peak_rss_mb']:.0f}"
        lines.append(
            f"| {r['dir']} | {r['input_gb']:.3f} | {r['seconds']:.1f} | {r['gb_per_s']:.3f} | {r['workers']} | "
            f"{r['peak_rss_mb']:.0f} ({r['start_rss_mb']:.0f}) | {worker} | "
            f"{r['file_gb']:.3f} GB of files, {r['available_gb']:.1f} GB available: {r['page_cache']} |"
        )
    return "\n".join(lines)
