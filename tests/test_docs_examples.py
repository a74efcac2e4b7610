"""Every Python example of the README and of the docs pages runs as written (in a scratch folder).

The sweep example runs 26 points of 50 episodes (about a minute); here its episode count is cut
to 2, the only change made to any example.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCKS = [
    (page.relative_to(ROOT).as_posix(), i, code)
    for page in PAGES
    for i, code in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(encoding="utf-8"), re.S))
]


def test_the_readme_and_the_usage_page_have_examples():
    pages = {page for page, _, _ in BLOCKS}
    assert {"README.md", "docs/usage.md"} <= pages


@pytest.mark.slow
@pytest.mark.parametrize(("page", "index", "code"), BLOCKS, ids=[f"{p}-{i}" for p, i, _ in BLOCKS])
def test_example_runs(page, index, code, tmp_path):
    if "run_sweep(" in code:
        code = code.replace("episodes=50", "episodes=2")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{page} example {index} failed:\n{code}\n{proc.stderr[-2000:]}"
