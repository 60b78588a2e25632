"""Fail if the Python environment that runs this holds a CUDA build of torch or any nvidia-* package.

    .venv/bin/python scripts/check_no_cuda.py

The CPU install (`make run`, `make test`, the CPU image) must never pull the CUDA wheels (several GB):
PyPI's plain `torch` on Linux x86_64 is the CUDA build, and any package asking for an unpinned torch
would bring it with its nvidia-* runtime libraries. Exit 0 and one line when clean; exit 1 naming
what was found otherwise.
"""

from __future__ import annotations

import importlib.metadata as metadata
import re
import sys


def cuda_packages() -> list[str]:
    """`name==version` of every installed distribution that is CUDA: nvidia-*, or torch built with CUDA."""
    found = []
    for dist in metadata.distributions():
        name = dist.metadata["Name"] or ""
        canonical = re.sub(r"[-_.]+", "-", name).lower()
        version = dist.version
        if canonical.startswith("nvidia-") or (canonical == "torch" and re.search(r"\+cu\d+", version)):
            found.append(f"{name}=={version}")
    return sorted(found)


def main() -> int:
    found = cuda_packages()
    if found:
        print(f"check_no_cuda: {sys.prefix} holds CUDA packages, not the CPU build: {', '.join(found)}", file=sys.stderr)
        return 1
    torch_version = metadata.version("torch") if _installed("torch") else "not installed"
    print(f"check_no_cuda: {sys.prefix}: no nvidia-* package, torch {torch_version}")
    return 0


def _installed(name: str) -> bool:
    try:
        metadata.version(name)
    except metadata.PackageNotFoundError:
        return False
    return True


if __name__ == "__main__":
    sys.exit(main())
