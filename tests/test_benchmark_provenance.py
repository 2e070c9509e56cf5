"""The commit and time a benchmark table names (``benchmarks.common.provenance``)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from benchmarks import common


def _git(root: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(root), "-c", "user.name=t", "-c", "user.email=t@t",
                           *args], capture_output=True, text=True, check=True).stdout.strip()


def test_names_the_commit_and_marks_changes_to_the_measured_code_only(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _git(tmp_path, "init", "-q")
    (tmp_path / "drivers").mkdir()
    (tmp_path / "drivers" / "bus.py").write_text("x = 1\n")
    (tmp_path / "README.md").write_text("tables\n")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-q", "-m", "one")
    commit = _git(tmp_path, "rev-parse", "--short", "HEAD")
    monkeypatch.setattr(common, "_ROOT", tmp_path)
    stamp = r", \d{4}-\d\d-\d\d \d\d:\d\d UTC$"
    assert re.fullmatch(f"commit {commit}{stamp}", common.provenance())
    (tmp_path / "README.md").write_text("new tables\n")  # --write changes docs, not code
    assert re.fullmatch(f"commit {commit}{stamp}", common.provenance())
    (tmp_path / "drivers" / "bus.py").write_text("x = 2\n")
    assert re.fullmatch(f"commit {commit} \\+ changes{stamp}", common.provenance())


def test_a_copy_without_git_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(common, "_ROOT", tmp_path)
    assert re.fullmatch(r"commit unknown, \d{4}-\d\d-\d\d \d\d:\d\d UTC", common.provenance())
