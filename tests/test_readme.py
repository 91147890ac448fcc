"""Every Python block of README.md runs on its own (fresh namespace, empty working folder)."""
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def test_readme_has_python_blocks():
    assert len(BLOCKS) >= 4  # denoise, spatially varying blur, family, spherical shading


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_block_runs_self_contained(index, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # blocks that write files write them here
    code = compile(BLOCKS[index], f"README.md python block {index + 1}", "exec")
    exec(code, {"__name__": "__readme__"})  # a fresh namespace: every name must be defined in the block
    assert capsys.readouterr().out.strip()  # each block prints what it computed
