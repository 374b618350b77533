"""Every Python block of the README runs as written, so none rots.

Each block runs in its own interpreter in a scratch folder where ``tests/`` is the clone's (the
blocks name the shipped crops as ``tests/data/...``, as a reader in the clone's top folder would),
so whatever a block writes stays out of the clone.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BLOCKS = re.findall(r"^```python\n(.*?)^```$", (ROOT / "README.md").read_text(encoding="utf-8"), re.M | re.S)


def _label(block: str) -> str:
    """The block's first statement that is not an import, as its test id."""
    lines = [line for line in block.splitlines() if line.strip() and not line.startswith(("import ", "from "))]
    return lines[0][:40] if lines else block.splitlines()[0][:40]


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 7


@pytest.mark.parametrize("block", BLOCKS, ids=[_label(b) for b in BLOCKS])
def test_readme_block_runs(block, tmp_path):
    (tmp_path / "tests").symlink_to(ROOT / "tests", target_is_directory=True)
    script = tmp_path / "block.py"
    script.write_text(block, encoding="utf-8")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    completed = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                               timeout=600, env=env)
    assert completed.returncode == 0, completed.stderr[-3000:]
