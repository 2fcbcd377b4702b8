"""The README's "Python" section runs as written (its code blocks in order, in a scratch folder)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks(section: str) -> list[str]:
    """The ```python blocks of the README section titled ``section``."""
    text = README.read_text(encoding="utf-8")
    start = text.index(f"## {section}\n")
    end = text.find("\n## ", start + 1)
    return re.findall(r"```python\n(.*?)```", text[start : end if end > 0 else None], re.S)


def test_python_section_runs(tmp_path, monkeypatch, capsys):
    blocks = python_blocks("Python")
    assert len(blocks) == 2  # the notebook example and the online example
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)  # noqa: S102
    assert (tmp_path / "knee.png").stat().st_size > 10_000
    assert (tmp_path / "walk.recon3d.csv").is_file()
    out = capsys.readouterr().out
    error_deg = float(re.search(r"knee RMS error ([0-9.]+) deg", out).group(1))
    assert error_deg < 1.0  # 5 mm marker noise: well below a degree
    belief = namespace["belief"]
    assert belief.status.value == "converged"
    assert abs(belief.q[namespace["knee"]] - namespace["truth"][-1, namespace["knee"]]) < 0.03
