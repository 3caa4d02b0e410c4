"""The committed default study as it ran: every template notebook has its executed twin in figures/notebooks/
(`make figures` publishes them), with outputs and figure links that open from a fresh clone."""

import json
import re

import pytest

from hmg.paths import FIGURES, ROOT

TEMPLATES = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _code(nb: dict) -> list[str]:
    """A notebook's code cells' sources, without the parameters papermill injected."""
    cells = [c for c in nb["cells"] if c["cell_type"] == "code"]
    cells = [c for c in cells if "injected-parameters" not in c["metadata"].get("tags", [])]
    return ["".join(c["source"]) for c in cells]


@pytest.mark.parametrize("template", TEMPLATES, ids=[t.stem for t in TEMPLATES])
def test_every_template_has_its_executed_twin_in_the_committed_study(template):
    twin = FIGURES / "notebooks" / template.name
    assert twin.is_file(), f"{twin}: missing, expected `make figures` to publish it"
    nb = json.loads(twin.read_text())
    assert _code(nb) == _code(json.loads(template.read_text()))  # the template's steps, as they ran
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code[-1].get("outputs") and sum(len(c.get("outputs", [])) for c in code) >= 2  # its tables, as they ran
    assert nb["metadata"]["papermill"]["parameters"]["scale"] == "default"
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", twin.read_text()):
        assert not link.startswith("/") and (twin.parent / link).resolve().is_file(), link
