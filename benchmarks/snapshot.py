"""Publish benchmark results to the documentation: ``docs/benchmarks/data/<name>.json``.

    python benchmarks/snapshot.py bench-results/fusion.json [bench-results/poro.json ...]

A snapshot keeps the document's machine, date, command and mode, its tables and only the
results those tables show (:func:`_runner.trim`), so that it stays small (a few kB) and can
be committed. At docs build time ``docs/_ext/benchtables.py`` turns every snapshot into a
page with :func:`_runner.markdown`, the function that writes the ``.md`` beside each
benchmark's JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _runner import REPO_ROOT, trim  # noqa: E402

from voxlung.io.jsonio import write_json  # noqa: E402

#: where the documentation's snapshots live
SNAPSHOTS = REPO_ROOT / "docs" / "benchmarks" / "data"
#: a snapshot larger than this is refused (the results belong in bench-results/)
MAX_BYTES = 50_000


def snapshot(src: str | Path, dest_dir: Path = SNAPSHOTS) -> Path:
    """Write the snapshot of the benchmark document ``src`` into ``dest_dir``.

    Parameters
    ----------
    src : path
        A JSON document written by a benchmark (:func:`_runner.publish`).
    dest_dir : path
        The folder of snapshots (default the documentation's).

    Returns
    -------
    Path
        ``dest_dir / "<benchmark>.json"``.

    Raises
    ------
    ValueError
        When the document declares no tables, or its snapshot exceeds :data:`MAX_BYTES`.
    """
    doc = json.loads(Path(src).read_text(encoding="utf-8"))
    if not doc.get("tables"):
        raise ValueError(f"{src}: the document declares no tables (nothing to publish)")
    snap = trim(doc)
    size = len(json.dumps(snap, indent=1))
    if size > MAX_BYTES:
        raise ValueError(f"{src}: the snapshot is {size} bytes, more than {MAX_BYTES}")
    dest = Path(dest_dir) / f"{doc['benchmark']}.json"
    write_json(dest, snap, indent=1, what=f"{doc['benchmark']} benchmark snapshot")
    return dest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="+", type=Path, help="benchmark JSON documents")
    ap.add_argument("--dest", type=Path, default=SNAPSHOTS,
                    help="folder of the snapshots (default docs/benchmarks/data)")
    a = ap.parse_args(argv)
    for src in a.results:
        dest = snapshot(src, a.dest)
        print(f"{src} -> {dest} ({dest.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
