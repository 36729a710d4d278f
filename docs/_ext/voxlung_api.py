"""One page per module, each object documented once, under the name users import.

A stage package re-exports its public face (``from voxlung.mechanics import
MechanicsProblem``) from the modules that define it. This extension documents such an
object on the *package's* page only (its canonical name, ``voxlung.mechanics.MechanicsProblem``)
and leaves it off the defining module's page; a reference by any other path
(``voxlung.mechanics.problem.MechanicsProblem``, ``voxlung.VoxelGrid``) is resolved to the
canonical one. Objects that no package exports are documented where they are defined.

It also checks that ``api/index.rst`` lists every public package and module of
``voxlung`` (a new stage without a page fails the ``-W`` build).
"""

from __future__ import annotations

import importlib
import pkgutil
import re
from pathlib import Path

from sphinx.util import logging

logger = logging.getLogger(__name__)
ROOT_PACKAGE = "voxlung"


def _import(name: str):
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def canonical_module(obj) -> str | None:
    """The module or package an object is documented in: the shallowest package below the
    root whose ``__all__`` exports this very object, else the module that defines it."""
    mod = getattr(obj, "__module__", None)
    qual = getattr(obj, "__qualname__", None) or getattr(obj, "__name__", None)
    if not isinstance(mod, str) or not isinstance(qual, str) or "." in qual:
        return None
    if not mod.startswith(ROOT_PACKAGE + "."):
        return None
    parts = mod.split(".")
    for i in range(2, len(parts) + 1):
        name = ".".join(parts[:i])
        m = _import(name)
        if m is None:
            break
        if i < len(parts) and not hasattr(m, "__path__"):
            break
        if qual in getattr(m, "__all__", ()) and getattr(m, qual, None) is obj:
            return name
    return mod


def _skip_non_canonical(app, what, name, obj, skip, options):
    """``autodoc-skip-member``: a module's member is documented only on its canonical page."""
    if what != "module" or skip:
        return None
    doc = getattr(app.env, "current_document", None)       # Sphinx ≥ 8.2
    here = (getattr(doc, "autodoc_module", "") if doc is not None
            else app.env.temp_data.get("autodoc:module", ""))
    home = canonical_module(obj)
    if here and home is not None and home != here:
        return True
    return None


def _drop_object_base(app, name, obj, options, bases):
    """``autodoc-process-bases``: no "Bases: object" line under every plain class."""
    bases[:] = [b for b in bases if b is not object]


def _walk(path: str):
    """The Python object a dotted path names, or None: the longest importable module, then
    attributes (a dataclass field or an annotated attribute of a class counts)."""
    parts = path.split(".")
    for k in range(len(parts), 0, -1):
        obj = _import(".".join(parts[:k]))
        if obj is None:
            continue
        for i, attr in enumerate(parts[k:], start=k):
            if hasattr(obj, attr):
                obj = getattr(obj, attr)
            elif isinstance(obj, type) and any(
                    attr in getattr(c, "__dataclass_fields__", {})
                    or attr in getattr(c, "__annotations__", {}) for c in obj.__mro__):
                return parts[:k], parts[k:], (i == len(parts) - 1)
            else:
                return None
        return parts[:k], parts[k:], True
    return None


def _documented(domain, name: str):
    """(docname, node_id) of a documented object or module called ``name``."""
    if name in domain.objects:
        e = domain.objects[name]
        return e.docname, e.node_id
    if name in domain.modules:
        e = domain.modules[name]
        return e.docname, e.node_id
    return None


def _resolve_alias(app, env, node, contnode):
    """A ``py`` reference that Sphinx could not resolve, but that names an existing object:
    link it to that object's canonical documentation (or the closest documented owner:
    its class, its module). A path that names nothing stays a warning: a broken reference."""
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "").lstrip(".~")
    domain = env.get_domain("py")
    mod, cls = node.get("py:module"), node.get("py:class")
    candidates = [target]
    if mod and cls:
        candidates.append(f"{mod}.{cls}.{target}")
    if mod:
        candidates.append(f"{mod}.{target}")
    # a docstring's short names are those of the module that holds it, which need not be
    # the page it is shown on (a package page shows its submodules' objects)
    owner = re.search(r"docstring of ([\w.]+)", node.source or "")
    if owner:
        parts = owner.group(1).split(".")
        candidates += [".".join([*parts[:k], target]) for k in range(len(parts), 1, -1)]
        walked = _walk(owner.group(1))   # and of the module that defines it
        if walked is not None and walked[1]:
            obj = _import(".".join(walked[0]))
            for attr in walked[1]:
                obj = getattr(obj, attr, None)
                home = getattr(obj, "__module__", None)
                if isinstance(home, str):
                    candidates.append(f"{home}.{target}")
                    qual = getattr(obj, "__qualname__", "")
                    if isinstance(qual, str) and qual:
                        candidates.append(f"{home}.{qual}.{target}")
    for cand in candidates:
        if not cand.startswith(ROOT_PACKAGE + ".") and cand != ROOT_PACKAGE:
            continue
        walked = _walk(cand)
        if walked is None:
            continue
        mod_parts, attrs, _ = walked
        names = []
        if attrs:
            top = getattr(_import(".".join(mod_parts)), attrs[0], None)
            home = canonical_module(top) if top is not None else None
            if home is not None:
                names.append([*home.split("."), *attrs])
            if home is None and top is not None:   # data: find it documented by identity
                for full in domain.objects:
                    if full.endswith("." + attrs[0]):
                        owner, _, leaf = full.rpartition(".")
                        m = _import(owner)
                        if m is not None and getattr(m, leaf, None) is top:
                            names.append([*owner.split("."), *attrs])
                            break
        names.append(cand.split("."))
        for parts in names:
            for k in range(len(parts), 0, -1):
                hit = _documented(domain, ".".join(parts[:k]))
                if hit is not None:
                    return _refnode(app, node, contnode, *hit)
    return None


def _refnode(app, node, contnode, docname, node_id):
    from sphinx.util.nodes import make_refnode

    return make_refnode(app.builder, node["refdoc"], docname, node_id, contnode)


def _listed_in_api_index(app) -> None:
    index = Path(app.srcdir) / "api" / "index.rst"
    if not index.is_file():
        return
    listed = set(re.findall(r"^\s+(voxlung[\w.]*)\s*$", index.read_text(), re.M))
    root = importlib.import_module(ROOT_PACKAGE)
    for info in pkgutil.iter_modules(root.__path__):
        name = f"{ROOT_PACKAGE}.{info.name}"
        if not info.name.startswith("_") and name not in listed:
            logger.warning(f"{name} is not listed in api/index.rst: it has no API page",
                           location=str(index))


def setup(app):
    app.connect("autodoc-skip-member", _skip_non_canonical)
    app.connect("autodoc-process-bases", _drop_object_base)
    app.connect("missing-reference", _resolve_alias)
    app.connect("builder-inited", _listed_in_api_index)
    return {"parallel_read_safe": True, "parallel_write_safe": True}

