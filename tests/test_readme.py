"""Every Python example of the README runs as written (in a scratch folder).

The sweep example runs 26 points of 50 episodes (about a minute); here its episode count is cut
to 2, the only change made to any example.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)


def test_the_readme_has_examples():
    assert len(BLOCKS) >= 5


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index, tmp_path):
    code = BLOCKS[index]
    if "run_sweep(" in code:
        code = code.replace("episodes=50", "episodes=2")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"README example {index} failed:\n{code}\n{proc.stderr[-2000:]}"
