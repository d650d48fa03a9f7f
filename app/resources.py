"""Where the dashboard's files and the migrations are: inside the package in an installed
wheel (``app/static``, ``app/migrations``, see ``setup.py``), at the top of a checkout."""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def resource_dir(name: str) -> Path:
    """``static`` or ``migrations``, wherever this installation keeps it."""
    installed = _PACKAGE / name
    return installed if installed.is_dir() else _PACKAGE.parent / name


STATIC_DIR = resource_dir("static")
MIGRATIONS_DIR = resource_dir("migrations")
