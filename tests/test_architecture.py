"""The house drawn from the code's own imports (issue 24; DESIGN §10).

Rooms are the stage packages of ``voxlung/`` (``io``, ``segment``, ``phantom``,
``mechanics``, ``registration``, ``fusion``, ``inverse``, ``validation``, ``scene``,
``pipeline``, ``report``, ``cli``, ``cases``), the ground-floor modules (``grid``,
``lattice``, ``errors``, ``threads``) and ``kernels``. Every import is read from the
source (module-level and inside functions alike), so a lazy import counts as an arrow.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GROUND = ("grid", "lattice", "errors", "threads", "version")
STAGES = ("io", "segment", "phantom", "mechanics", "registration", "fusion", "inverse",
          "validation", "scene", "pipeline", "report", "cli", "cases")
#: the declared order, bottom first: a room imports only rooms of lower rank
RANK = {"kernels": 0, "errors": 0, "grid": 1, "lattice": 2, "threads": 0, "version": 0, "io": 3,
        "segment": 4, "mechanics": 4, "fusion": 4, "registration": 5, "inverse": 5,
        "validation": 5, "phantom": 6, "scene": 7, "pipeline": 8, "report": 9, "cli": 10,
        "cases": 10}
#: the inline helpers of ``kernels/hex8.py`` that its sibling kernels share (numba inlines
#: them; making them public would put them in the kernels' API)
KERNEL_HELPERS = {"_box_dense", "_box_product", "_sparse_modal_product", "_wht8", "_wht8_t",
                  "_butterfly", "_generic_element", "_modal", "_scatter"}


def _module_name(path: Path) -> str:
    if path.is_relative_to(ROOT / "kernels"):
        rel = path.relative_to(ROOT / "kernels").with_suffix("")
        parts = ["voxlung", "kernels", *rel.parts]
    else:
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


@cache
def _imports() -> list[tuple[str, str, str | None]]:
    """(importing module, imported module, imported name or None) for every voxlung import."""
    out = []
    files = [f for f in (ROOT / "voxlung").rglob("*.py")
             if not f.is_relative_to(ROOT / "voxlung" / "kernels")]
    files += list((ROOT / "kernels").rglob("*.py"))
    for f in files:
        me = _module_name(f)
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"), str(f))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if node.module.split(".")[0] == "voxlung":
                    for a in node.names:
                        out.append((me, node.module, a.name))
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == "voxlung":
                        out.append((me, a.name, None))
    return out


def _room(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None   # the package root itself is no room


def room_graph() -> dict[str, set[str]]:
    """Room → rooms it imports (its own room excluded)."""
    g: dict[str, set[str]] = {}
    for me, mod, name in _imports():
        a, b = _room(me), _room(mod)
        if b is None and name is not None:
            b = name if name in RANK else None
        if a is None or b is None or a == b:
            continue
        g.setdefault(a, set()).add(b)
    return g


def floors(g: dict[str, set[str]]) -> dict[str, int]:
    """Each room's floor: 1 + the highest floor it imports (a room importing nothing: 1)."""
    memo: dict[str, int] = {}

    def f(r, stack=()):
        if r in stack:
            raise AssertionError(f"import circle: {' -> '.join((*stack, r))}")
        if r not in memo:
            memo[r] = 1 + max((f(s, (*stack, r)) for s in g.get(r, ())), default=0)
        return memo[r]

    for r in set(g) | {s for v in g.values() for s in v}:
        f(r)
    return memo


def test_each_stage_is_one_folder_and_the_top_holds_only_the_ground_floor():
    top = sorted(p.stem for p in (ROOT / "voxlung").glob("*.py") if p.stem != "__init__")
    assert top == sorted(GROUND), f"flat modules at the top of voxlung/: {top}"
    pkgs = sorted(p.name for p in (ROOT / "voxlung").iterdir()
                  if p.is_dir() and not p.is_symlink() and (p / "__init__.py").is_file())
    assert pkgs == sorted(STAGES)
    # the one link: kernels/ seen from the package, as it installs (voxlung.kernels)
    assert (ROOT / "voxlung" / "kernels").resolve() == (ROOT / "kernels").resolve()


def test_no_circles_and_at_most_eight_floors():
    """Each ground-floor module and kernels counted as a room of its own (the strict count)."""
    fl = floors(room_graph())
    assert max(fl.values()) <= 8, sorted(fl.items(), key=lambda kv: kv[1])


def test_no_arrow_runs_back_up():
    up = sorted((a, b) for a, bs in room_graph().items() for b in bs if RANK[b] >= RANK[a])
    assert up == [], f"imports against the declared order: {up}"


def test_no_stage_imports_the_root_package():
    """``voxlung/__init__`` draws every stage in behind it (``register``, ``fuse``, ...):
    a stage that asks it for anything imports the whole house."""
    bad = sorted({me for me, mod, _ in _imports() if mod == "voxlung" and me != "voxlung"})
    assert bad == [], f"import from the root package (use voxlung.version etc.): {bad}"


def test_kernels_import_nothing_of_voxlung():
    bad = sorted({(me, mod) for me, mod, _ in _imports()
                  if me.startswith("voxlung.kernels") and not mod.startswith("voxlung.kernels")})
    assert bad == []


def test_no_private_name_crosses_a_module_boundary():
    bad = []
    for me, mod, name in _imports():
        hidden = [p for p in mod.split(".") if p.startswith("_") and not p.startswith("__")]
        if me.startswith("voxlung.kernels") and name in KERNEL_HELPERS:
            continue
        if (name and name.startswith("_") and not name.startswith("__")) and mod != me:
            bad.append(f"{me}: from {mod} import {name}")
        elif hidden and not _inside(me, mod):
            bad.append(f"{me}: imports the private module {mod}")
    assert bad == [], "\n".join(bad)


def _inside(me: str, mod: str) -> bool:
    """``mod`` is a private module of the package that ``me`` belongs to."""
    pkg = mod.rsplit(".", 1)[0]
    return me == pkg or me.startswith(pkg + ".")


def test_the_measure_sees_a_planted_violation(tmp_path, monkeypatch):
    """The house test can fail: an arrow up and a circle are found."""
    g = {"io": {"grid"}, "grid": {"io"}}
    try:
        floors(g)
    except AssertionError as e:
        assert "circle" in str(e)
    else:  # pragma: no cover
        raise AssertionError("a circle was not found")
    assert floors({"report": {"pipeline"}, "pipeline": {"scene"}}) == {
        "scene": 1, "pipeline": 2, "report": 3}


#: the longest a function outside kernels/ may be, in code lines (docstring, comments and
#: blank lines not counted): a longer one mixes concerns and splits (issue 24)
MAX_FUNCTION_LINES = 80


def _code_lines(fn: ast.FunctionDef, lines: list[str]) -> int:
    body = fn.body
    first = body[0]
    doc = isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
        and isinstance(first.value.value, str)
    start = (first.end_lineno + 1) if doc else first.lineno
    code = [ln for ln in lines[start - 1:fn.end_lineno]
            if ln.strip() and not ln.strip().startswith("#")]
    return len(code)


def long_functions(limit: int = MAX_FUNCTION_LINES) -> list[tuple[int, str]]:
    """(code lines, "module:function") of every function outside kernels/ over ``limit``."""
    out = []
    for f in (ROOT / "voxlung").rglob("*.py"):
        if f.is_relative_to(ROOT / "voxlung" / "kernels"):
            continue
        src = f.read_text(encoding="utf-8")
        lines = src.splitlines()
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = _code_lines(node, lines)
                if n > limit:
                    out.append((n, f"{_module_name(f)}:{node.name}"))
    return sorted(out, reverse=True)


def test_no_function_outside_the_kernels_is_longer_than_80_code_lines():
    assert long_functions() == []


def test_the_length_measure_counts_code_only():
    src = ('def f():\n    """doc\n\n    more doc\n    """\n    # a comment\n\n'
           '    x = 1\n    return x\n')
    fn = ast.parse(src).body[0]
    assert _code_lines(fn, src.splitlines()) == 2
