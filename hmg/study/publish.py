"""The executed study, to read: an executed notebook copied beside the figures it made (`<figures>/notebooks/`),
its outputs as they ran, with every path under the project's root made relative to where the copy lies, so that
its figure links open in JupyterLab from a fresh clone; papermill's timings are left out, since they say when
and how fast it ran, not what it found."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from hmg.io import write_text
from hmg.paths import ROOT, shown

TIMINGS = ("start_time", "end_time", "duration")
# A Markdown image or link with a relative target (no scheme, not absolute): REPORT.md's, relative to the figures.
RELATIVE_LINK = re.compile(r"(\]\()(?![a-z][a-z0-9+.-]*:|/|#)([^)\s]+)\)")


def _relative(text: str, out_dir: Path) -> str:
    """`text` with the project's absolute root replaced by its path relative to `out_dir`."""
    root = os.path.relpath(ROOT, out_dir)
    return text.replace(f"{ROOT}/", f"{root}/").replace(str(ROOT), root)


def _from_figures(markdown: str, figures: Path, out_dir: Path) -> str:
    """Links relative to the figures directory (the report's, shown in a notebook) made relative to `out_dir`."""

    def move(m: re.Match) -> str:
        target = m.group(2)
        if (figures / target).exists() and not (out_dir / target).exists():
            target = os.path.relpath(figures / target, out_dir)
        return f"{m.group(1)}{target})"

    return RELATIVE_LINK.sub(move, markdown)


def _outputs(cell: dict, figures: Path, out_dir: Path) -> None:
    for output in cell.get("outputs", []):
        if "text" in output:
            output["text"] = _relative("".join(output["text"]), out_dir)
        for mime, value in output.get("data", {}).items():
            if mime.startswith("text/") or mime.endswith("json"):
                text = _relative("".join(value) if isinstance(value, list) else str(value), out_dir)
                output["data"][mime] = _from_figures(text, figures, out_dir) if mime == "text/markdown" else text


def publish_notebook(executed: str | os.PathLike, figures: str | os.PathLike) -> Path:
    """Copy an executed notebook into `<figures>/notebooks/` (written whole, then renamed); returns its path."""
    executed, out_dir = Path(executed), Path(figures) / "notebooks"
    try:
        nb = json.loads(executed.read_text())
        cells = nb["cells"]
    except (OSError, ValueError, KeyError) as e:
        raise FileNotFoundError(
            f"{shown(executed)}: not an executed notebook ({type(e).__name__}: {e}); make figures writes them"
        ) from None
    # A step may print nothing (its figures shown by link); what marks it executed is its code cells' counts.
    unrun = [i for i, c in enumerate(cells) if c.get("cell_type") == "code" and c.get("execution_count") is None]
    if unrun:
        raise ValueError(
            f"{shown(executed)}: cell {unrun[0]} (code) never ran, expected a notebook that papermill executed"
        )
    for cell in cells:
        for key in TIMINGS:
            cell.get("metadata", {}).get("papermill", {}).pop(key, None)
        _outputs(cell, Path(figures), out_dir)
    papermill = nb.get("metadata", {}).get("papermill", {})
    for key in (*TIMINGS, "input_path", "output_path"):
        papermill.pop(key, None)
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_text(out_dir / executed.name, json.dumps(nb, indent=1, ensure_ascii=False) + "\n")
