import subprocess
from pathlib import Path

import pytest

from vlarmor.runinfo import code_dirty


def git(root: Path, *args: str) -> None:
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=root,
                   check=True, capture_output=True)


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    for name in ("src/pkg/mod.py", "benchmarks/bench.py", "benchmarks/results/bench.json",
                 "README.md", "pyproject.toml"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("0\n")
    git(tmp_path, "init", "-q")
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-qm", "init")
    return tmp_path


def test_a_clean_checkout_is_not_dirty(repo):
    assert not code_dirty(repo)


@pytest.mark.parametrize("name", ["src/pkg/mod.py", "benchmarks/bench.py", "pyproject.toml",
                                  "src/pkg/new.py"])
def test_changed_or_new_code_is_dirty(repo, name):
    (repo / name).write_text("1\n")
    assert code_dirty(repo)


@pytest.mark.parametrize("name", ["benchmarks/results/bench.json", "README.md",
                                  "benchmarks/results/other.json", "notes.txt"])
def test_results_and_docs_are_not_code(repo, name):
    (repo / name).write_text("1\n")
    assert not code_dirty(repo)
