"""The executed study, to read: executed notebooks copied beside their figures with relative paths
(`python -m hmg publish`)."""

import json
from pathlib import Path

from hmg.__main__ import main
from hmg.study.publish import publish_notebook


def executed(root: Path) -> Path:
    """A notebook as papermill leaves it, run in a checkout at `root`."""
    nb = {
        "cells": [
            {"cell_type": "markdown", "metadata": {}, "source": ["# a step"]},
            {
                "cell_type": "code",
                "metadata": {
                    "papermill": {"start_time": "2026-12-22T12:00:00", "duration": 3.5, "status": "completed"}
                },
                "execution_count": 1,
                "source": ["display(Markdown(...))"],
                "outputs": [
                    {"output_type": "stream", "name": "stderr", "text": [f"[12:00] training {root}/runs/x\n"]},
                    {
                        "output_type": "display_data",
                        "metadata": {},
                        "data": {
                            "text/markdown": f"![c]({root}/figures/curves.png) ![r](curves.png) [w](https://x.org)",
                            "text/plain": "<Markdown>",
                        },
                    },
                ],
            },
        ],
        "metadata": {"papermill": {"duration": 9.0, "input_path": "notebooks/x.ipynb", "parameters": {"scale": "s"}}},
        "nbformat": 4,
        "nbformat_minor": 5,
    }
    path = root / "runs" / "s" / "notebooks" / "03_models.ipynb"
    path.parent.mkdir(parents=True)
    (root / "figures").mkdir()
    (root / "figures" / "curves.png").write_bytes(b"")
    path.write_text(json.dumps(nb))
    return path


def test_a_published_notebook_links_its_figures_relatively_and_drops_timings(tmp_path, monkeypatch):
    monkeypatch.setattr("hmg.study.publish.ROOT", tmp_path)  # a checkout at tmp_path
    out = publish_notebook(executed(tmp_path), tmp_path / "figures")
    assert out == tmp_path / "figures" / "notebooks" / "03_models.ipynb"
    text = out.read_text()
    assert str(tmp_path) not in text and "start_time" not in text and "input_path" not in text
    nb = json.loads(text)
    outputs = nb["cells"][1]["outputs"]
    assert outputs[0]["text"] == "[12:00] training ../../runs/x\n"
    # from figures/notebooks/: the absolute link, and the report's link relative to the figures
    assert (
        outputs[1]["data"]["text/markdown"] == "![c](../../figures/curves.png) ![r](../curves.png) [w](https://x.org)"
    )
    assert nb["metadata"]["papermill"]["parameters"] == {"scale": "s"}
    assert nb["cells"][1]["metadata"]["papermill"] == {"status": "completed"}


def test_an_executed_notebook_that_printed_nothing_is_published(tmp_path, monkeypatch):
    monkeypatch.setattr("hmg.study.publish.ROOT", tmp_path)
    path = executed(tmp_path)
    nb = json.loads(path.read_text())
    nb["cells"][1]["outputs"] = []  # a step whose figure is saved, not shown
    path.write_text(json.dumps(nb))
    out = publish_notebook(path, tmp_path / "figures")
    assert json.loads(out.read_text())["cells"][1]["execution_count"] == 1


def test_publish_refuses_what_is_not_an_executed_notebook(tmp_path, capsys):
    template = tmp_path / "t.ipynb"
    template.write_text(json.dumps({"cells": [{"cell_type": "code", "outputs": [], "source": []}], "metadata": {}}))
    assert main(["publish", str(template), "--scale", "smoke", "--runs", str(tmp_path)]) == 2
    assert "cell 0 (code) never ran, expected a notebook that papermill executed" in capsys.readouterr().err
    (tmp_path / "bad.ipynb").write_text("{")
    assert main(["publish", str(tmp_path / "bad.ipynb"), "--scale", "smoke", "--runs", str(tmp_path)]) == 2
    assert "not an executed notebook" in capsys.readouterr().err
    assert not (tmp_path / "smoke" / "figures" / "notebooks").exists() or not any(
        (tmp_path / "smoke" / "figures" / "notebooks").iterdir()
    )
