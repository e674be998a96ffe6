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
]


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


@pytest.mark.parametrize("block", _python_blocks(ROOT / "README.md"))
def test_readme_python_blocks_run(block):
    exec(compile(block, "README.md", "exec"), {"__name__": "__readme__"})


@pytest.mark.parametrize("name", DOCTEST_MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest(s) failed in {name}"
