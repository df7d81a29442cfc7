"""Which source a run ran: the git commit of the installed tree, whether it had uncommitted changes.

A run directory's `config.json` carries `source`, one entry per start of the run (a resumed run
appends one), so a figure taken from a run can name the code that produced it even when the run
spans commits. Outside a git checkout (an installed wheel) the entry says so instead of guessing.
"""

from __future__ import annotations

import datetime
import json
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]  # the tree `services` is imported from


def source_revision(root: Path = ROOT) -> dict:
    """{"commit": full hash, "dirty": uncommitted changes to tracked files} of the checkout at
    `root`, or {"commit": None} when `root` is not one (or git is missing)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, check=True,
                              timeout=10).stdout.strip()  # fmt: skip

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != root.resolve():
            return {"commit": None}  # `root` sits inside some other repository
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return {"commit": None}
    return {"commit": commit, "dirty": dirty}


def with_source(config: dict, previous: Path, *, root: Path = ROOT) -> dict:
    """`config` with its `source` list: the entries of the `config.json` at `previous` (a resumed
    run's), then this start's revision and UTC time."""
    entries = []
    if previous.is_file():
        try:
            old = json.loads(previous.read_text()).get("source", [])
            entries = [e for e in old if isinstance(e, dict)] if isinstance(old, list) else []
        except (OSError, ValueError, AttributeError):
            entries = []
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return {**config, "source": [*entries, {**source_revision(root), "started": started}]}
