"""JSON for reports: the one encoder of numpy values, strict about non-finite numbers.

Every JSON file voxlung writes (run reports, registration reports, benchmark
results, HDF5 attributes) goes through :func:`to_json` / :func:`write_json`, so
numpy scalars and arrays, paths and dataclasses serialise the same way
everywhere, and a NaN or infinity is refused with the key that holds it instead
of being written as the bare ``NaN`` token (which is not JSON).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from voxlung.errors import InputError
from voxlung.io.atomic import write_text_atomic

__all__ = ["json_default", "to_json", "write_json", "find_non_finite"]


def json_default(o: Any) -> Any:
    """``default=`` hook of :func:`json.dumps` for numpy values, paths and dataclasses."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def find_non_finite(obj: Any, path: str = "$") -> str | None:
    """Location (``$.key[i]``) of the first NaN/inf in ``obj``, or None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else path
    if isinstance(obj, dict):
        for k, v in obj.items():
            hit = find_non_finite(v, f"{path}.{k}")
            if hit:
                return hit
        return None
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            hit = find_non_finite(v, f"{path}[{i}]")
            if hit:
                return hit
        return None
    if isinstance(obj, (np.generic, np.ndarray)) or dataclasses.is_dataclass(obj):
        return find_non_finite(json_default(obj), path)
    return None


def to_json(obj: Any, *, indent: int | None = 2, what: str = "report") -> str:
    """Serialise ``obj`` as strict JSON.

    Raises
    ------
    InputError
        ``obj`` holds a NaN or infinity (the message names where): a report with
        non-finite numbers is a failed computation, not a result.
    """
    try:
        return json.dumps(obj, indent=indent, allow_nan=False, default=json_default)
    except ValueError:
        where = find_non_finite(obj) or "?"
        raise InputError(f"the {what} holds a non-finite number at {where}; refusing to write "
                         "invalid JSON (NaN/inf mean a computation failed upstream)") from None


def write_json(path: str | Path, obj: Any, *, indent: int | None = 2,
               what: str = "report") -> Path:
    """Write ``obj`` as strict JSON to ``path`` atomically (nothing partial on failure)."""
    path = Path(path)
    text = to_json(obj, indent=indent, what=what) + "\n"
    write_text_atomic(path, text)
    return path
