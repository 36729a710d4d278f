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


def _readme_commands():
    """``{command: [options]}`` from the README's Commands block."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.search(r"## Commands\s+```text\n(.*?)```", text, re.S).group(1)
    commands, current = {}, None
    for line in block.splitlines():
        if line.startswith("voxlung "):
            current = line.split()[1]
            commands.setdefault(current, [])
        if current:
            commands[current] += re.findall(r"(?<![\w-])(--?[a-z][a-z-]*)", line)
    return commands


def test_readme_commands_and_options_exist():
    """Every command and option the README shows is one the CLI accepts (the README once
    showed `bench ... --quick`, which the phantom benchmark rejected)."""
    import argparse

    from voxlung.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    documented = _readme_commands()
    assert {"demo", "phantom", "segment", "register", "bench"} <= set(documented)
    for command, options in documented.items():
        assert command in sub.choices, command
        parser = sub.choices[command]
        known = {o for a in parser._actions for o in a.option_strings}
        for a in parser._actions:  # nested actions (`voxlung scene init`)
            if isinstance(a, argparse._SubParsersAction):
                known |= {o for p in a.choices.values() for b in p._actions
                          for o in b.option_strings}
        missing = sorted(set(options) - known)
        assert not missing, f"README shows `voxlung {command}` options it lacks: {missing}"
