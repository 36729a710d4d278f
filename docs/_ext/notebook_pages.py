"""The notebooks of ``notebooks/*.py`` as documentation pages, never executed.

The notebooks are jupytext percent-format scripts: ``# %% [markdown]`` starts a markdown
cell (its lines carry a leading ``# ``), ``# %%`` a code cell. At ``builder-inited`` each one
becomes ``docs/notebooks/<name>.md`` (markdown cells as they are, code cells as Python
blocks) and ``docs/notebooks/index.md`` lists them. The folder is generated (git-ignored);
a page is rewritten only when its notebook changed, so incremental builds stay incremental.
"""

from __future__ import annotations

import re
from pathlib import Path

CELL = re.compile(r"^# %%(?P<rest>.*)$")


def _strip_header(lines: list[str]) -> list[str]:
    """Drop the jupytext YAML header (``# ---`` … ``# ---``) at the top."""
    if lines and lines[0].strip() == "# ---":
        for i in range(1, len(lines)):
            if lines[i].strip() == "# ---":
                return lines[i + 1:]
    return lines


def cells(text: str) -> list[tuple[str, list[str]]]:
    """``[(kind, lines)]`` with kind ``"markdown"`` or ``"code"``, in notebook order."""
    out: list[tuple[str, list[str]]] = []
    kind, body = None, []
    for line in _strip_header(text.splitlines()):
        m = CELL.match(line)
        if m:
            if kind is not None:
                out.append((kind, body))
            kind = "markdown" if "[markdown]" in m.group("rest") else "code"
            body = []
        elif kind is not None:
            body.append(line)
    if kind is not None:
        out.append((kind, body))
    return out


def _markdown(lines: list[str]) -> list[str]:
    out = []
    for line in lines:
        if line.startswith("# "):
            out.append(line[2:])
        elif line.rstrip() == "#":
            out.append("")
        else:
            out.append(line)
    return out


def _trim(lines: list[str]) -> list[str]:
    while lines and not lines[0].strip():
        lines = lines[1:]
    while lines and not lines[-1].strip():
        lines = lines[:-1]
    return lines


def notebook_markdown(path: Path, repo_path: str) -> str:
    """One notebook as a MyST page."""
    parts: list[str] = []
    title_done = False
    for kind, body in cells(path.read_text(encoding="utf-8")):
        body = _trim(body)
        if not body:
            continue
        if kind == "markdown":
            md = _markdown(body)
            parts.append("\n".join(md))
            if not title_done and md and md[0].startswith("# "):
                title_done = True
                parts.append(
                    f"```{{note}}\nRendered from `{repo_path}` without running it. Open it "
                    "in JupyterLab with jupytext, or run it as a script: "
                    f"`python3 {repo_path}` (`VOXLUNG_SMALL=1` for the small inputs the "
                    "tests use).\n```")
        else:
            parts.append("```python\n" + "\n".join(body) + "\n```")
    if not title_done:
        parts.insert(0, f"# {path.stem}\n")
    return "\n\n".join(parts) + "\n"


def _write_if_changed(path: Path, text: str) -> None:
    if not path.is_file() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")


def _title(page: str, fallback: str) -> str:
    for line in page.splitlines():
        if line.startswith("# "):
            return line[2:].strip()
    return fallback


def generate(app) -> None:
    src = Path(app.confdir).parent / "notebooks"
    out = Path(app.srcdir) / "notebooks"
    out.mkdir(exist_ok=True)
    books = sorted(src.glob("*.py"))
    names = {"index.md"}
    entries = []
    for nb in books:
        page = notebook_markdown(nb, f"notebooks/{nb.name}")
        _write_if_changed(out / f"{nb.stem}.md", page)
        names.add(f"{nb.stem}.md")
        entries.append((nb.stem, _title(page, nb.stem)))
    for stale in out.glob("*.md"):
        if stale.name not in names:
            stale.unlink()
    index = ["# Notebooks", "",
             "Notebooks are jupytext percent-format scripts in `notebooks/`; each builds its "
             "inputs itself (the phantom, or the POPI CT when it is on the machine) and the "
             "test suite runs every one of them on small inputs (`VOXLUNG_SMALL=1`). The "
             "pages below show them unrun.", "",
             "```{toctree}", ":maxdepth: 1", "", *[stem for stem, _ in entries], "```", ""]
    _write_if_changed(out / "index.md", "\n".join(index))


def setup(app):
    app.connect("builder-inited", generate)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
