"""numba's cache folder keyed on a hash of the compiled sources, as the tests key it (``tests/helpers.py``).

numba's on-disk cache does not notice an edit to a compiled function in another file than its caller, so a
benchmark could time a stale compilation; a folder per source hash compiles every edit afresh. Import this module
before anything imports numba.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from pathlib import Path


def numba_cache_dir() -> Path:
    """The folder for the ``dualmpc`` that ``import dualmpc`` finds (``PYTHONPATH`` decides which)."""
    spec = importlib.util.find_spec("dualmpc")
    assert spec is not None and spec.origin is not None, "dualmpc is not importable"
    digest = hashlib.sha256()
    for f in sorted((Path(spec.origin).resolve().parent / "_numba").glob("*.py")):
        digest.update(f.name.encode())
        digest.update(f.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dualmpc-numba"
    return base / digest.hexdigest()[:16]


os.environ.setdefault("NUMBA_CACHE_DIR", str(numba_cache_dir()))
