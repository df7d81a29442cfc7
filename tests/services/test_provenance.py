"""A run's config.json names the source it ran: the commit and whether tracked files had changes."""

from __future__ import annotations

import json
import subprocess

from services.provenance import ROOT, source_revision, with_source


def _git(repo, *args: str) -> str:
    env = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t", "PATH": "/usr/bin:/bin"}  # fmt: skip
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True,
                          env=env).stdout.strip()  # fmt: skip


def test_the_revision_of_a_checkout_its_changes_and_a_directory_outside_git(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    _git(repo, "add", "a.py")
    _git(repo, "commit", "-q", "-m", "one")
    head = _git(repo, "rev-parse", "HEAD")
    assert source_revision(repo) == {"commit": head, "dirty": False}
    (repo / "new.txt").write_text("untracked files do not count")
    assert source_revision(repo) == {"commit": head, "dirty": False}
    (repo / "a.py").write_text("x = 2\n")
    assert source_revision(repo) == {"commit": head, "dirty": True}
    # a directory inside another repository is not a checkout of the code; nor is a bare folder
    (repo / "sub").mkdir()
    assert source_revision(repo / "sub") == {"commit": None}
    (tmp_path / "plain").mkdir()
    assert source_revision(tmp_path / "plain") == {"commit": None}


def test_each_start_of_a_run_appends_its_source(tmp_path):
    path = tmp_path / "config.json"
    first = with_source({"seed": 0}, path)
    assert first["seed"] == 0 and len(first["source"]) == 1
    entry = first["source"][0]
    assert entry["commit"] == source_revision(ROOT)["commit"] and entry["started"].endswith("+00:00")
    path.write_text(json.dumps(first))
    second = with_source({"seed": 0}, path)
    assert second["source"][0] == entry and len(second["source"]) == 2
    path.write_text("{not json")  # a damaged file loses its history, not the run
    assert len(with_source({}, path)["source"]) == 1
