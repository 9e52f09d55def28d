"""Results folders: never mixed with earlier results, never written by two runs at once."""

from __future__ import annotations

import fcntl
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lbdu_gtsam.errors import DataError

LOCK_NAME = ".lock"


def _entries(out: Path) -> list[Path]:
    return [p for p in out.iterdir() if p.name != LOCK_NAME]


def check_out_dir(out: Path) -> None:
    """``out`` is a folder or does not exist yet."""
    if out.exists() and not out.is_dir():
        raise DataError(out, "exists and is not a folder (--out names a results folder)")


def prepare_out_dir(out: str | Path, *, overwrite: bool, inputs: tuple[Path, ...] = ()) -> Path:
    """``out`` created, or emptied with ``overwrite``; a non-empty ``out`` without it is refused
    (the earlier results would mix with the new ones). ``inputs`` (the data the command
    reads) must not lie inside a folder to be emptied."""
    out = Path(out)
    check_out_dir(out)
    if out.is_dir() and _entries(out):
        if not overwrite:
            raise DataError(out, "not empty (it holds earlier results); pass --overwrite to "
                            "replace them, or choose another --out")
        clear_out_dir(out, inputs)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(out, f"cannot create the folder ({e.strerror or e})") from None
    return out


def clear_out_dir(out: Path, inputs: tuple[Path, ...] = ()) -> None:
    """Remove everything in ``out`` (not ``out`` itself, nor its lock file). Refused where
    ``out`` holds the working directory, the home folder or an input."""
    real = out.resolve()
    guarded = [Path.cwd(), Path.home(), *inputs]
    for g in guarded:
        g = Path(g).resolve()
        if g == real or real in g.parents:
            raise DataError(out, f"--overwrite would delete {g}: refusing; choose another --out")
    for p in _entries(out):
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        except OSError as e:
            raise DataError(p, f"--overwrite cannot remove it ({e.strerror or e})") from None


@contextmanager
def locked(out: Path, command: str) -> Iterator[None]:
    """Hold an exclusive lock on ``out`` for the block; a second holder fails at once."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        f = open(out / LOCK_NAME, "a+")
    except OSError as e:
        raise DataError(out, f"cannot create the lock file ({e.strerror or e})") from None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            pid = f.read().strip() or "?"
            raise DataError(out, f"another `lbdu {command}` (pid {pid}) is writing into this "
                            "folder; wait for it to finish or choose another --out") from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
