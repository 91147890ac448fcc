"""The docs gallery is current: every figure records the hash of the script that drew it."""
import importlib.util
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _tool():
    spec = importlib.util.spec_from_file_location("record_gallery", DOCS / "record_gallery.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_gallery_figure_is_newer_than_its_script():
    problems = _tool().stale_figures()
    assert not problems, "stale gallery (rerun the scripts, then python docs/record_gallery.py):\n" + "\n".join(problems)


def test_the_check_detects_a_changed_script(tmp_path, monkeypatch):
    tool = _tool()
    (tmp_path / "examples").mkdir()
    gallery = tmp_path / "docs" / "_static" / "gallery"
    gallery.mkdir(parents=True)
    script = tmp_path / "examples" / "plot_demo.py"
    script.write_text("print('a')  # writes 'plot_demo.png'\n")
    (gallery / "plot_demo.png").write_bytes(b"png")
    monkeypatch.setattr(tool, "ROOT", tmp_path)
    monkeypatch.setattr(tool, "GALLERY", gallery)
    assert tool.stale_figures() == ["plot_demo.png: no recorded script hash (plot_demo.png.sha256)"]
    assert tool.main([]) == 0 and tool.stale_figures() == []
    script.write_text("print('b')  # writes 'plot_demo.png'\n")
    assert tool.stale_figures() == ["plot_demo.png: examples/plot_demo.py changed since the figure was drawn; rerun it"]
