"""Writing files the safe way: atomically, never over something the user made unless asked."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from egoshot.errors import UserError


def check_output_path(path: str | os.PathLike, force: bool = False) -> Path:
    """Fail early, with a clear message, if ``path`` exists (without ``force``) or cannot be written."""
    path = Path(path)
    if path.exists() and not force:
        raise UserError(f"{path} already exists: choose another path or pass --force to overwrite it")
    check_writable_folder(path.parent if str(path.parent) else Path("."))
    return path


def check_writable_folder(folder: Path) -> None:
    """Create ``folder`` if needed and prove it can be written to, or raise a one-line UserError."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the folder {folder}: {e.strerror or e}") from None
    try:  # the only reliable test of writability is to write
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".egoshot-probe-"):
            pass
    except OSError as e:
        raise UserError(f"cannot write to {folder}: {e.strerror or e}") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent or ".")
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextlib.contextmanager
def atomic_folder(out: str | os.PathLike, force: bool = False) -> Iterator[Path]:
    """Yield a hidden folder beside ``out`` to fill; rename it onto ``out`` only if the block succeeds.

    An existing ``out`` is replaced only with ``force`` (checked before and after the work).
    """
    out = Path(out)
    if out.exists() and not force:
        raise UserError(f"{out} already exists: choose another --out or pass --force")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            if not force:
                raise UserError(f"{out} already exists: choose another --out or pass --force")
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
