"""Writes docs/api.md from the docstrings of every public class and function.

    python docs/gen_api.py
"""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

MODULES = [
    "torchrl_mcnn.functional",
    "torchrl_mcnn.memories.bank",
    "torchrl_mcnn.memories.search",
    "torchrl_mcnn.memories.builders",
    "torchrl_mcnn.memories.neural_gas",
    "torchrl_mcnn.memories.kmeans",
    "torchrl_mcnn.memories.snapping",
    "torchrl_mcnn.memories.ivf",
    "torchrl_mcnn.modules.normalization",
    "torchrl_mcnn.modules.mlp",
    "torchrl_mcnn.modules.mcnn",
    "torchrl_mcnn.envs.transforms",
    "torchrl_mcnn.objectives.common",
    "torchrl_mcnn.objectives.mcnn",
    "torchrl_mcnn.modules.nonparametric",
    "torchrl_mcnn.modules.probabilistic",
    "torchrl_mcnn.modules.trust_region",
    "torchrl_mcnn.modules.wrapper",
    "torchrl_mcnn.modules.chunking",
    "torchrl_mcnn.modules.bet",
    "torchrl_mcnn.objectives.bet",
    "torchrl_mcnn.modules.diffusion",
    "torchrl_mcnn.objectives.diffusion",
    "torchrl_mcnn.objectives.calql",
    "torchrl_mcnn.tasks",
    "torchrl_mcnn.data.loading",
    "torchrl_mcnn.data.flatten",
    "torchrl_mcnn.data.registry",
    "torchrl_mcnn.data.pointmaze",
    "torchrl_mcnn.data.adroit",
    "torchrl_mcnn.data.mjrl_policy",
    "torchrl_mcnn.data.windows",
    "torchrl_mcnn.data.chunks",
    "torchrl_mcnn.envs.factory",
    "torchrl_mcnn.evaluation",
    "torchrl_mcnn.modules.dynamics",
    "torchrl_mcnn.selection",
    "torchrl_mcnn.rendering",
]


def _signature(obj) -> str:
    try:
        return str(inspect.signature(obj))
    except (TypeError, ValueError):
        return "(...)"


def render() -> str:
    out = ["# API reference", "", "Generated from the docstrings by `python docs/gen_api.py`; do not edit by hand.", ""]
    for name in MODULES:
        module = importlib.import_module(name)
        out += [f"## `{name}`", "", inspect.cleandoc(module.__doc__ or "").split("\n\n")[0], ""]
        for public in getattr(module, "__all__", []):
            obj = getattr(module, public)
            if not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue
            if getattr(obj, "__module__", name) != name:
                continue
            kind = "class" if inspect.isclass(obj) else "def"
            sig = _signature(obj.__init__ if inspect.isclass(obj) else obj).replace("(self, ", "(").replace("(self)", "()")
            out += [f"### {kind} `{public}{sig}`", "", inspect.cleandoc(obj.__doc__ or "(no docstring)"), ""]
            if inspect.isclass(obj):
                for mname, member in inspect.getmembers(obj):
                    if mname.startswith("_") or not (inspect.isfunction(member) or isinstance(member, property)):
                        continue
                    if mname not in obj.__dict__:
                        continue
                    doc = inspect.cleandoc(member.__doc__ or "")
                    if not doc:
                        continue
                    first = doc.split("\n\n")[0].replace("\n", " ")
                    msig = "" if isinstance(member, property) else _signature(member).replace("(self, ", "(").replace("(self)", "()")
                    out.append(f"- `{mname}{msig}`: {first}")
                out.append("")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    path = Path(__file__).resolve().parent / "api.md"
    path.write_text(render())
    print(f"wrote {path}")
