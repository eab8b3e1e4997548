"""Repository-relative paths, so notebooks run from any working directory."""

from __future__ import annotations

from pathlib import Path

__all__ = ["REPO_ROOT", "resolve"]

REPO_ROOT = Path(__file__).resolve().parents[1]


def resolve(path) -> Path:
    """An absolute path: relative paths are taken against the repository root."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else (REPO_ROOT / p)
