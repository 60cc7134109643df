"""Where a model comes from: the commit of the checkout that trains or exports it."""

from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit(repo_dir: str | Path | None = None) -> tuple[str, bool]:
    """(commit hash, dirty) of the checkout holding this file; ("unknown", False) without git."""
    cwd = Path(repo_dir) if repo_dir else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain"], cwd=cwd, capture_output=True, text=True, check=True, timeout=30
        ).stdout
        return commit, bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        return "unknown", False


__all__ = ["git_commit"]
