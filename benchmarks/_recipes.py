"""The recipe modules the benchmark scripts drive: ``recipes/benchmark.py`` and ``recipes/mcnn_offline/utils.py``.

    from _recipes import ROOT, benchmark, utils   # in a script of benchmarks/
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
for _path in (ROOT / "recipes", ROOT / "recipes" / "mcnn_offline"):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

import benchmark  # noqa: E402
import utils  # noqa: E402

__all__ = ["ROOT", "benchmark", "utils"]
