"""Record, next to each gallery PNG, the SHA-256 of the example script that drew it.

Run after regenerating figures (``python examples/<name>.py --out docs/_static/gallery``)::

    python docs/record_gallery.py            # writes docs/_static/gallery/<figure>.png.sha256
    python docs/record_gallery.py --check    # exit 1 listing stale or unrecorded figures

``tests/test_gallery.py`` runs the check, so a script changed without redrawing its figures fails
the test suite. Which PNGs belong to a script is decided as in ``docs/conf.py``: the PNG names the
script spells out, or files starting with its name.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path
from typing import Dict, List

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
GALLERY = DOCS / "_static" / "gallery"


def _figures() -> Dict[Path, List[str]]:
    sys.path.insert(0, str(DOCS))
    from conf import _example_pngs

    return {s: _example_pngs(s, GALLERY) for s in sorted((ROOT / "examples").glob("plot_*.py"))}


def _digest(script: Path) -> str:
    return hashlib.sha256(script.read_bytes()).hexdigest()


def _record_line(script: Path) -> str:
    return f"{_digest(script)}  examples/{script.name}\n"


def stale_figures() -> List[str]:
    """Problems, one line each: a script without figures, a figure without or with an old hash."""
    problems = []
    for script, pngs in _figures().items():
        if not pngs:
            problems.append(f"examples/{script.name}: no figure in {GALLERY.relative_to(ROOT)}")
        for png in pngs:
            record = GALLERY / f"{png}.sha256"
            if not record.is_file():
                problems.append(f"{png}: no recorded script hash ({record.name})")
            elif record.read_text() != _record_line(script):
                problems.append(f"{png}: examples/{script.name} changed since the figure was drawn; rerun it")
    for record in GALLERY.glob("*.png.sha256"):
        if not (GALLERY / record.name[: -len(".sha256")]).is_file():
            problems.append(f"{record.name}: records a figure that is gone")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 if a figure is stale")
    args = ap.parse_args(argv)
    if args.check:
        problems = stale_figures()
        print("\n".join(problems) or "gallery up to date")
        return 1 if problems else 0
    for script, pngs in _figures().items():
        for png in pngs:
            (GALLERY / f"{png}.sha256").write_text(_record_line(script))
            print(f"recorded {png} <- examples/{script.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
