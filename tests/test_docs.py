"""User docs state measured results, not internal targets, and render math without a network."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _included_text(rst: Path) -> str:
    """The text of an .rst page plus what its ``.. include::`` directives pull in (end-before honoured)."""
    text = rst.read_text()
    parts = [text]
    for m in re.finditer(r"^\.\. include:: (\S+)\n((?:   :.*\n)*)", text, flags=re.M):
        body = (rst.parent / m.group(1)).read_text()
        end = re.search(r":end-before: (.+)", m.group(2))
        parts.append(body.split(end.group(1))[0] if end else body)
    return "\n".join(parts)


def test_no_internal_targets_in_user_docs():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.rst"))]
    for page in pages:
        text = _included_text(page) if page.suffix == ".rst" else page.read_text()
        for word in ("MISSED", "MET (", "(target >=", "(target <="):
            assert word not in text, (page.name, word)


def test_math_is_rendered_offline():
    conf = (ROOT / "docs" / "conf.py").read_text()
    assert '"sphinx-mathjax-offline"' in conf  # bundles MathJax into _static; no CDN
    setup = (ROOT / "setup.py").read_text()
    assert "sphinx-mathjax-offline" in setup
