"""The README's Python blocks and the library's docstring examples run as written."""

from __future__ import annotations

import doctest
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

DOCTEST_MODULES = [
    "torchrl_mcnn.functional",
    "torchrl_mcnn.memory_bank",
    "torchrl_mcnn.builders",
    "torchrl_mcnn.actor",
    "torchrl_mcnn.transform",
    "torchrl_mcnn.loss",
    "torchrl_mcnn.baselines",
    "torchrl_mcnn.tasks",
    "torchrl_mcnn.data.flatten",
    "torchrl_mcnn.data.registry",
]


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


DOC_BLOCKS = [
    pytest.param(block, id=f"{path.name}-{i}")
    for path in [ROOT / "README.md", ROOT / "docs" / "getting_started.md"]
    for i, block in enumerate(_python_blocks(path))
    if "download=True" not in block  # needs internet
]


@pytest.mark.parametrize("block", DOC_BLOCKS)
def test_doc_python_blocks_run(block, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    exec(compile(block, "doc", "exec"), {"__name__": "__doc_block__"})


@pytest.mark.parametrize("name", DOCTEST_MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest(s) failed in {name}"


def test_api_reference_is_up_to_date():
    import sys

    sys.path.insert(0, str(ROOT / "docs"))
    import gen_api

    assert (ROOT / "docs" / "api.md").read_text() == gen_api.render(), "run `python docs/gen_api.py`"
