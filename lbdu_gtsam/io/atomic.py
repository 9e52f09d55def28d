"""Results written whole or not at all.

Every writer of results goes through :func:`atomic_path`: it writes under a temporary
folder next to the target (same file system, so the final ``os.replace`` is atomic)
and renames when done. A failed or interrupted write leaves the earlier file, or
nothing, never a partial one; an ``OSError`` (a full disk, a read-only folder) becomes
a one-line :class:`DataError` naming the target.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lbdu_gtsam.errors import DataError


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path with ``path``'s name (so suffix-driven writers keep their format);
    renamed to ``path`` when the block ends, removed when it raises. ``path`` may be a
    file or a folder (a ROS2 bag, a figures folder); an existing folder is replaced whole."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp_dir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    except OSError as e:
        raise _write_error(path, e) from None
    try:
        yield tmp_dir / path.name
        if path.is_dir() and not path.is_symlink():
            os.replace(path, tmp_dir / ".old")  # set aside, removed with tmp_dir below
        os.replace(tmp_dir / path.name, path)
    except OSError as e:
        raise _write_error(path, e) from None
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


def write_text(path: str | Path, text: str) -> None:
    """``path.write_text(text)``, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _write_error(path: Path, e: OSError) -> DataError:
    return DataError(path, f"cannot write ({e.strerror or e}); nothing was written")
