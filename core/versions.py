"""What a session records about the software and files it ran with: package versions, the sha256
of a file, and a file's path relative to the repository (never an absolute path: what the server
returns must not reveal the machine's file system)."""

from __future__ import annotations

import hashlib
import importlib.metadata
import platform
from pathlib import Path

#: the repository root (``core/`` lives in it)
REPO_ROOT = Path(__file__).resolve().parent.parent

#: distributions whose versions a session records (name in the record → distribution name)
PACKAGES = {"assent": "assent", "numpy": "numpy", "torch": "torch", "pybullet": "pybullet",
            "opencv": "opencv-python-headless", "viser": "viser", "fastapi": "fastapi", "sqlalchemy": "sqlalchemy"}


def package_version(name: str) -> str | None:
    """The installed version of distribution ``name``, or None when it is not installed."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def software_versions() -> dict:
    """Python's version and those of :data:`PACKAGES` (None for one that is not installed)."""
    return {"python": platform.python_version(), **{k: package_version(v) for k, v in PACKAGES.items()}}


def file_sha256(path: str | Path | None) -> str | None:
    """Hex sha256 of a file's bytes (read in 1 MiB chunks), or None when there is no such file."""
    if path is None or not Path(path).is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def repo_relative(path: str | Path | None) -> str | None:
    """``path`` relative to the repository (``models/flap_unet.pt``), POSIX-style; a file outside
    the repository is named by its file name alone, so no absolute path is ever recorded."""
    if path is None:
        return None
    p = Path(path).resolve()
    try:
        return p.relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return p.name


def model_version(path: str | Path) -> dict:
    """``{"path": <repository-relative>, "sha256": …}`` of a model's weights file."""
    return {"path": repo_relative(path), "sha256": file_sha256(path)}
