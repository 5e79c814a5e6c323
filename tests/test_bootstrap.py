"""What the bootstrap leaves in .venv that the suite's time depends on."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(Path(sys.prefix).resolve() != (REPO / ".venv").resolve()
                    or not (REPO / ".venv" / ".bootstrapped").is_file(),
                    reason="runs in the .venv that scripts/bootstrap.sh made")
@pytest.mark.parametrize("package", ["torch", "open_clip", "zarr", "dask"])
def test_the_bootstrap_compiles_the_packages_bytecode(package: str) -> None:
    """Where PYTHONDONTWRITEBYTECODE is set (this machine and CI), Python never caches what it compiles, so a
    package installed without its .pyc (uv's default) is compiled again by every process: `import torch, open_clip`
    took 14-16 s instead of 6-7, and the suite 842 s on a fresh clone instead of 525."""
    spec = importlib.util.find_spec(package)
    assert spec is not None and spec.origin is not None
    cached = Path(importlib.util.cache_from_source(spec.origin))
    assert cached.is_file(), f"{spec.origin}: no compiled bytecode ({cached.name}); scripts/bootstrap.sh installs " \
                             f"with --compile-bytecode"
