"""Runs every benchmark (``make bench``); pass ``--quick`` for small sizes."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_core  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    bench_core.main(argv)


if __name__ == "__main__":
    main()
