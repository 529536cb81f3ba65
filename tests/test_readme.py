"""The README's API tour runs as written (its python blocks, in order, in a scratch directory), and its
quick start is the two commands the guide promises."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _section(title: str) -> str:
    return README.split(f"## {title}", 1)[1].split("\n## ", 1)[0]


def test_quick_start_is_two_commands():
    block = re.search(r"```bash\n(.*?)```", _section("Quick start"), re.DOTALL).group(1)
    assert len(block.strip().splitlines()) == 2


def test_api_tour_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", _section("A tour of the API"), re.DOTALL)
    assert len(blocks) >= 3
    scope: dict = {}
    for i, code in enumerate(blocks):
        try:
            exec(compile(code, f"README.md: tour block {i + 1}", "exec"), scope)  # noqa: S102
        except Exception as err:  # noqa: BLE001 (any failure: name the block that broke)
            pytest.fail(f"README tour block {i + 1} failed: {type(err).__name__}: {err}")
    assert scope["result"].image.shape == (1, 64, 64, 3)


def test_readme_is_a_front_door():
    assert len(README.splitlines()) <= 450
