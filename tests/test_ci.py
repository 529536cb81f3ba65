"""CI runs what the README tells a contributor to run."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_test_command_is_what_ci_runs():
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if "python -m pytest" in line]
    assert len(ci) == 1, ci
    command = ci[0].replace(" -q", "")  # CI installs quietly; the commands are otherwise the same
    assert "ruff check momoprt_torch scripts tests" in command
    assert command in (ROOT / "README.md").read_text().splitlines()
