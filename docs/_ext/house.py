"""The house, drawn at build time: declared layers and the imports the code really makes.

``.. house::`` reads the layer contract from ``pyproject.toml`` (``[tool.importlinter]``,
the contract of type ``layers``, top layer first) and the room graph that
``tests/test_architecture.py`` draws from the source (every ``voxlung`` import, lazy ones
included), and shows one row per layer: its rooms and what each imports. A page that
describes the house can then not drift from it.

``.. cli-reference::`` shows ``voxlung COMMAND --help`` for every command of
:func:`voxlung.cli.build_parser`, so the command reference is the parser's own text.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
from pathlib import Path

from sphinx.util.docutils import SphinxDirective
from sphinx.util.parsing import nested_parse_to_nodes

try:  # Python ≥ 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def declared_layers(root: Path) -> list[list[str]]:
    """The rooms of each layer, top first, from the import-linter ``layers`` contract."""
    cfg = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))
    for contract in cfg.get("tool", {}).get("importlinter", {}).get("contracts", []):
        if contract.get("type") == "layers":
            return [[r.strip() for r in layer.split("|")] for layer in contract["layers"]]
    raise ValueError("pyproject.toml declares no import-linter layers contract")


def measured_graph(root: Path) -> dict[str, set[str]]:
    """Room → rooms it imports, as ``tests/test_architecture.py`` draws it."""
    spec = importlib.util.spec_from_file_location("_house_test_architecture",
                                                  root / "tests" / "test_architecture.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.room_graph()


class House(SphinxDirective):
    has_content = False

    def run(self):
        root = Path(self.env.app.confdir).parent
        self.env.note_dependency(str(root / "pyproject.toml"))
        layers = declared_layers(root)
        graph = measured_graph(root)
        lines = [".. list-table::", "   :header-rows: 1", "   :widths: 8 22 70", "",
                 "   * - layer", "     - rooms", "     - imports (measured from the source)"]
        for i, rooms in enumerate(layers):
            lines.append(f"   * - {len(layers) - i}")
            lines.append("     - " + ", ".join(f"``{r}``" for r in rooms))
            deps = [f"``{r}`` → " + (", ".join(sorted(graph.get(r, ()))) or "nothing")
                    for r in rooms]
            if len(deps) == 1:
                lines.append(f"     - {deps[0]}")
            else:
                lines.append(f"     - | {deps[0]}")
                lines += [f"       | {d}" for d in deps[1:]]
        return nested_parse_to_nodes(self.state, "\n".join(lines))


class CliReference(SphinxDirective):
    has_content = False

    def run(self):
        from voxlung.cli import build_parser

        parser = build_parser()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        lines = []
        for name, p in sub.choices.items():
            p.formatter_class = functools.partial(p.formatter_class, width=92)
            title = f"voxlung {name}"
            lines += [title, "-" * len(title), "", "::", ""]
            lines += [f"    {ln}" if ln.strip() else "" for ln in p.format_help().splitlines()]
            lines.append("")
        return nested_parse_to_nodes(self.state, "\n".join(lines),
                                     allow_section_headings=True)


def setup(app):
    app.add_directive("house", House)
    app.add_directive("cli-reference", CliReference)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
