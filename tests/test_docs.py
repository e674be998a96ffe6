"""The README's Python blocks and the library's docstring examples run as written."""

from __future__ import annotations

import doctest
import importlib
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

sys.path.insert(0, str(ROOT / "docs"))
import gen_api  # noqa: E402

#: every module of the API reference runs its docstring examples
DOCTEST_MODULES = gen_api.MODULES


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


DOC_BLOCKS = [
    pytest.param(block, id=f"{path.name}-{i}")
    for path in [ROOT / "README.md", ROOT / "docs" / "getting_started.md", ROOT / "docs" / "reliability.md",
                 ROOT / "docs" / "backbones.md", ROOT / "docs" / "online.md"]
    for i, block in enumerate(_python_blocks(path))
    if "download=True" not in block and not block.startswith("# sketch")  # needs internet / a sketch
]


@pytest.mark.parametrize("block", DOC_BLOCKS)
def test_doc_python_blocks_run(block, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    exec(compile(block, "doc", "exec"), {"__name__": "__doc_block__"})


@pytest.mark.parametrize("name", DOCTEST_MODULES)
def test_docstring_examples(name, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))  # examples that set it are undone afterwards
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest(s) failed in {name}"


def test_api_reference_is_up_to_date():
    assert (ROOT / "docs" / "api.md").read_text() == gen_api.render(), "run `python docs/gen_api.py`"


@pytest.mark.parametrize("package", ["torchrl_mcnn", "torchrl_mcnn.modules", "torchrl_mcnn.memories",
                                     "torchrl_mcnn.objectives", "torchrl_mcnn.envs", "torchrl_mcnn.data"])
def test_every_name_a_namespace_exports_can_be_imported(package):
    import importlib

    module = importlib.import_module(package)
    missing = [name for name in getattr(module, "__all__", []) if not hasattr(module, name)]
    assert not missing, f"{package}.__all__ names what it does not import: {missing}"


def test_every_library_module_with_public_names_is_in_the_api_reference():
    """A new module (e.g. ``modules.wrapper``) must be listed in ``docs/gen_api.py`` to appear in ``docs/api.md``."""
    import pkgutil

    import torchrl_mcnn

    missing = []
    for info in pkgutil.walk_packages(torchrl_mcnn.__path__, prefix="torchrl_mcnn."):
        if info.ispkg or info.name.rsplit(".", 1)[-1].startswith("_") or info.name.endswith("__main__"):
            continue
        module = importlib.import_module(info.name)
        if getattr(module, "__all__", None) and info.name not in gen_api.MODULES:
            missing.append(info.name)
    assert not missing, f"modules with public names missing from docs/gen_api.py MODULES: {missing}"
