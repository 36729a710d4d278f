"""The README's set-up commands are the ones CI runs."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _bash_blocks(text):
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", text, re.S)]


def test_ci_runs_exactly_the_readme_test_command():
    blocks = _bash_blocks((ROOT / "README.md").read_text(encoding="utf-8"))
    test_cmd = next(b for b in blocks if "pytest" in b)
    ci_text = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    ci_lines = [ln.strip() for ln in ci_text.splitlines()]
    assert test_cmd in ci_lines


def test_readme_demo_command_is_the_console_script():
    blocks = _bash_blocks((ROOT / "README.md").read_text(encoding="utf-8"))
    demo_cmd = next(b for b in blocks if "voxlung demo" in b)
    assert demo_cmd.startswith("python3 -m pip install -e .")
    pyproject = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    assert 'voxlung = "voxlung.cli:main"' in pyproject
