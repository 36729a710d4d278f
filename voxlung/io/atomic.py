"""Write files so that nothing partial is left behind when something fails.

Every writer in :mod:`voxlung.io` produces its output inside a private temporary
folder next to the destination, then moves each finished file into place with
``os.replace`` (atomic on one file system). On any error the temporary folder
is removed and the destination is untouched.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def staging_dir(destination: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``destination``; its files move to the destination's folder
    (same names) when the block ends without error, and are deleted otherwise.
    """
    destination = Path(destination)
    parent = destination.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{destination.name}.", suffix=".tmp", dir=parent))
    try:
        yield tmp
        for f in sorted(tmp.iterdir()):
            os.replace(f, parent / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    path = Path(path)
    with staging_dir(path) as tmp:
        (tmp / path.name).write_text(text, encoding="utf-8")
