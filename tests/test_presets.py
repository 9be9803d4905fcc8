"""Every notebook setting is a named preset in the library, and the notebooks read them from there."""

import json
import re
from pathlib import Path

import pytest

from vlm2vla_lab.core.errors import UnknownName
from vlm2vla_lab.teaching.notebooks import PRESETS, notebook_paths
from vlm2vla_lab.teaching.presets import NOTEBOOK_SETTINGS, notebook_settings, settings_table

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = notebook_paths(ROOT)


def _code(path: Path) -> str:
    cells = json.loads(path.read_text())["cells"]
    return "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")


def test_every_notebook_has_settings_for_every_preset():
    numbers = {p.name.split("_")[0] for p in NOTEBOOKS}
    assert numbers == set(NOTEBOOK_SETTINGS)
    for number, by_preset in NOTEBOOK_SETTINGS.items():
        assert set(by_preset) == set(PRESETS), number
        assert len({type(s) for s in by_preset.values()}) == 1, number


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_a_notebook_reads_its_sizes_from_its_presets_and_types_none_inline(path):
    code = _code(path)
    number = path.name.split("_")[0]
    assert f'notebook_settings("{number}", check_preset(PRESET))' in code
    assert not re.search(r"\}\[PRESET\]", code), "a dict of per-preset values typed in the notebook"


def test_notebooks_03_and_04_share_their_settings():
    for preset in PRESETS:
        assert notebook_settings("03", preset) is notebook_settings("04", preset)
    assert notebook_settings("03", "teach").n_demos == 32 and notebook_settings("03", "quick").n_demos == 4


def test_the_settings_table_and_unknown_names():
    table = settings_table("05")
    assert list(table.columns) == list(PRESETS) and table.loc["trials", "teach"] == 30
    assert table.loc["max_steps", "teach"] is None and table.loc["max_steps", "quick"] == 6
    with pytest.raises(UnknownName, match="05a"):
        notebook_settings("06", "teach")
    with pytest.raises(UnknownName, match="quick"):
        notebook_settings("05", "huge")
