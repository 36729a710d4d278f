"""The scene-file reference, generated from the scene declarations at build time.

``.. scene-reference::`` walks the frozen dataclasses of :mod:`voxlung.scene` from
:class:`~voxlung.scene.Scene` down (each nested declaration is one TOML table) and writes,
per table, its docstring and a table of its keys: the type and meaning from the numpydoc
``Attributes`` section, the default from the dataclass. The key names of a table are read
from the commented template (:func:`~voxlung.scene.scene_template`, ``voxlung scene init``)
and matched to the fields (``key``, or ``<table>_<key>`` for the chain's declaration, whose
fields are spread over several tables); a key no field matches keeps the template's value and
comment. ``.. scene-template::`` shows the template itself.

Only names of the package :mod:`voxlung.scene` are used, so the modules behind it may move.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import typing

from docutils import nodes
from docutils.parsers.rst import directives
from sphinx.util.docutils import SphinxDirective
from sphinx.util.parsing import nested_parse_to_nodes

KEY = re.compile(r"^(?P<key>[A-Za-z_]\w*)\s*=\s*(?P<rest>.*)$")
TABLE = re.compile(r"^\[(?P<name>[\w.]+)\]\s*(?:#\s?(?P<comment>.*))?$")


def _split_comment(text: str) -> tuple[str, str]:
    """``value  # comment`` → (value, comment), a ``#`` inside quotes being no comment."""
    quote = None
    for i, ch in enumerate(text):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return text[:i].strip(), text[i + 1:].strip()
    return text.strip(), ""


def template_tables(text: str) -> dict[str, dict[str, tuple[str, str, bool]]]:
    """``{table: {key: (value, comment, commented_out)}}`` from the scene template."""
    tables: dict[str, dict[str, tuple[str, str, bool]]] = {}
    current = None
    last_key = None
    for raw in text.splitlines():
        line = raw.strip()
        commented = line.startswith("#")
        body = line.lstrip("#").strip() if commented else line
        m = TABLE.match(body)
        if m and (not commented or m.group("name")):
            current = m.group("name")
            tables.setdefault(current, {})
            last_key = None
            continue
        if current is None:
            continue
        m = KEY.match(body)
        if m:
            value, comment = _split_comment(m.group("rest"))
            if value:
                tables[current][m.group("key")] = (value, comment, commented)
                last_key = m.group("key")
                continue
        if commented and last_key and raw.startswith(" ") and body:
            # a comment continued on the next line, aligned under the first
            v, c, cm = tables[current][last_key]
            tables[current][last_key] = (v, f"{c} {body}".strip(), cm)
        else:
            last_key = None
    return tables


def _toml(value) -> str:
    if value is None:
        return "(none)"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _nested(cls, name: str):
    """The dataclass a field of ``cls`` holds (``X`` or ``X | None``), or None."""
    hints = typing.get_type_hints(cls)
    tp = hints.get(name)
    for t in (tp, *typing.get_args(tp)):
        if isinstance(t, type) and dataclasses.is_dataclass(t):
            return t
    return None


def _attributes(cls) -> dict[str, tuple[str, list[str]]]:
    """``{field: (type, description lines)}`` from the numpydoc ``Attributes`` section."""
    from numpydoc.docscrape import NumpyDocString

    doc = NumpyDocString(inspect.cleandoc(cls.__doc__ or ""))
    out = {}
    for p in doc["Attributes"]:
        for name in (n.strip() for n in p.name.split(",")):
            out[name] = (p.type, list(p.desc))
    return out


def _summary(cls) -> list[str]:
    from numpydoc.docscrape import NumpyDocString

    doc = NumpyDocString(inspect.cleandoc(cls.__doc__ or ""))
    lines = list(doc["Summary"])
    if doc["Extended Summary"]:
        lines += ["", *doc["Extended Summary"]]
    return lines


def _literal(text: str) -> str:
    return f"``{text}``" if text and "`" not in text else text


def _table_rst(title: str, cls, prefix: str | None, keys: dict, *, fields=None,
               summary: bool = True) -> list[str]:
    """One TOML table: heading, the declaration's docstring, a list-table of its keys."""
    fields = fields if fields is not None else [
        f for f in dataclasses.fields(cls) if _nested(cls, f.name) is None]
    attrs = _attributes(cls)
    by_name = {f.name: f for f in fields}
    rows = []
    used = set()
    for key, (tvalue, comment, _) in keys.items():
        f = (by_name.get(f"{prefix}_{key}") if prefix else None) or by_name.get(key)
        if f is None and prefix and key == "enabled" and prefix in by_name:
            f = by_name[prefix]
        if f is not None:
            used.add(f.name)
            typ, desc = attrs.get(f.name, ("", []))
            d = _default(f)
            default = _toml(d) if d is not dataclasses.MISSING else "(required)"
            rows.append((key, typ or str(f.type), default, desc or ([comment] if comment else [])))
        else:
            rows.append((key, "", tvalue, [comment] if comment else []))
    if prefix is None:      # a declaration's fields the template does not show
        for f in fields:
            if f.name not in used and f.name not in keys:
                typ, desc = attrs.get(f.name, ("", []))
                d = _default(f)
                rows.append((f.name, typ or str(f.type),
                             _toml(d) if d is not dataclasses.MISSING else "(required)",
                             desc))
    # the docstrings' short references are those of the module that declares the table
    out = [title, "-" * len(title), "", f".. currentmodule:: {cls.__module__}", ""]
    if summary:
        out += [*_summary(cls), ""]
    out += [f"Declared by :class:`~voxlung.scene.{cls.__name__}`.", ""]
    out += [".. list-table::", "   :header-rows: 1", "   :widths: 18 22 14 46", "",
            "   * - key", "     - type", "     - default", "     - meaning"]
    for key, typ, default, desc in rows:
        out += [f"   * - ``{key}``", f"     - {_literal(typ)}", f"     - {_literal(default)}"]
        desc = [ln for ln in desc] or [""]
        out.append(f"     - {desc[0]}")
        out += [f"       {ln}" if ln.strip() else "" for ln in desc[1:]]
    return out + [""]


def reference_rst() -> list[str]:
    import voxlung.scene as scene

    Scene = scene.Scene
    tables = template_tables(scene.scene_template())
    out: list[str] = []
    # [scene]: the scene's own scalar fields that the template shows (name, description)
    top = [f for f in dataclasses.fields(Scene)
           if _nested(Scene, f.name) is None and f.name in tables.get("scene", {})]
    out += ["[scene]", "-------", "", *_summary(Scene), ""]
    out += _table_rst("[scene]", Scene, None, tables.get("scene", {}), fields=top,
                      summary=False)[3:]
    chain_sections = [s for s in getattr(scene, "CHAIN_SECTIONS", ()) if s in tables]
    for f in dataclasses.fields(Scene):
        cls = _nested(Scene, f.name)
        if cls is None:
            continue
        if f.name in tables:
            out += _table_rst(f"[{f.name}]", cls, None, tables[f.name])
            for g in dataclasses.fields(cls):
                sub = _nested(cls, g.name)
                name = f"{f.name}.{g.name}"
                if sub is not None:
                    out += _table_rst(f"[{name}]", sub, None, tables.get(name, {}))
        elif chain_sections:
            intro = f"The chain: {', '.join(f'``[{s}]``' for s in chain_sections)}"
            out += [intro, "-" * len(intro), "", *_summary(cls), ""]
            fields = [g for g in dataclasses.fields(cls) if _nested(cls, g.name) is None]
            for s in chain_sections:
                out += _table_rst(f"[{s}]", cls, s, tables[s], fields=fields, summary=False)
    return _demote_chain(out)


def _demote_chain(lines: list[str]) -> list[str]:
    """The chain's tables sit one heading level below its introduction."""
    out, in_chain = [], False
    for i, ln in enumerate(lines):
        if ln.startswith("The chain: ") and i + 1 < len(lines) and set(lines[i + 1]) == {"-"}:
            in_chain = True
            out.append(ln)
            continue
        if in_chain and set(ln) == {"-"} and out and out[-1].startswith("["):
            out.append("~" * len(ln))
            continue
        out.append(ln)
    return out


class SceneReference(SphinxDirective):
    has_content = False
    option_spec = {"debug": directives.flag}

    def run(self):
        text = "\n".join(reference_rst())
        if "debug" in self.options:
            print(text)
        return nested_parse_to_nodes(self.state, text, allow_section_headings=True)


class SceneTemplate(SphinxDirective):
    has_content = False

    def run(self):
        import voxlung.scene as scene

        text = scene.scene_template()
        block = nodes.literal_block(text, text)
        block["language"] = "toml"
        return [block]


def setup(app):
    app.add_directive("scene-reference", SceneReference)
    app.add_directive("scene-template", SceneTemplate)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
