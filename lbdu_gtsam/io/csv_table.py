"""Strict reader for the ASL numeric CSV files: an int64 ns stamp, then float columns.

Every ASL reader goes through :func:`read_numeric_csv`, so bad input fails the
same way everywhere: a :class:`DataError` naming the file, the line and what was
expected. Stamps are parsed as integers, never through float (a float64 holds
only ~16 significant digits, EuRoC stamps have 19).

The fast path hands the whole table to numpy; only when that fails does the slow
path walk the rows to find and name the first bad one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import check_increasing


@dataclass(frozen=True)
class NumericTable:
    """``t_ns`` (N,) int64, ``values`` (N, C-1) float64, ``lines`` (N,) 1-based line numbers."""

    t_ns: np.ndarray
    values: np.ndarray
    lines: np.ndarray
    header: str | None

    def __len__(self) -> int:
        return len(self.t_ns)


def read_text(path: Path) -> str:
    """The file's text, or a :class:`DataError` naming it (missing, unreadable, not text)."""
    try:
        return path.read_text()
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read as text ({e.__class__.__name__}: {e})") from None


def _data_rows(path: Path) -> tuple[list[str], list[int], str | None]:
    """Non-empty, non-comment lines and their line numbers; ``#`` lines are headers."""
    text = read_text(path)
    rows, lines, header = [], [], None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            if header is None:
                header = s
            continue
        if not rows and header is None and not any(map(_is_number, s.split(","))):
            # A first line of names without the '#' (e.g. "timestamp,px,..."); a row
            # with any number in it is data, and fails below if malformed.
            header = s
            continue
        rows.append(s)
        lines.append(lineno)
    return rows, lines, header


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _is_int(s: str) -> bool:
    s = s.strip()
    return s.lstrip("+-").isdigit()


def _ncols_text(ncols: tuple[int, ...]) -> str:
    return " or ".join(str(n) for n in ncols)


def read_numeric_csv(path: str | Path, ncols: int | tuple[int, ...], *, expected: str,
                     delimiter: str = ",", increasing: bool = True) -> NumericTable:
    """Read ``t_ns, v1, ..., v_{C-1}`` rows; all rows have the same count ``C`` in ``ncols``.

    ``expected`` describes the columns for error messages (e.g. ``"t[ns], w xyz, a xyz"``).
    With ``increasing``, stamps must strictly increase (no repeats, no going back).
    Values must be finite.
    """
    path = Path(path)
    ncols = (ncols,) if isinstance(ncols, int) else tuple(ncols)
    rows, lines, header = _data_rows(path)
    if not rows:
        what = "header only, no data rows" if header is not None else "empty file"
        raise DataError(path, f"{what} (expected rows of {_ncols_text(ncols)} columns: {expected})")
    try:
        cells = np.array([r.split(delimiter) for r in rows], dtype=str)
        if cells.ndim != 2 or cells.shape[1] not in ncols:
            raise ValueError
        cells = np.char.strip(cells)
        t_ns = cells[:, 0].astype(np.int64)
        values = cells[:, 1:].astype(np.float64)
    except (ValueError, OverflowError):
        _raise_first_bad_row(path, rows, lines, ncols, expected, delimiter)
        raise  # unreachable: the slow path always finds the bad row
    lines_a = np.asarray(lines, dtype=np.int64)
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        cell = str(cells[i, j + 1])
        raise DataError(path, f"column {j + 2} is {cell!r}; expected a finite number ({expected})",
                        line=lines[i])
    if increasing:
        check_increasing(path, t_ns, lines=lines_a)
    return NumericTable(t_ns, values, lines_a, header)


def _raise_first_bad_row(path: Path, rows: list[str], lines: list[int], ncols: tuple[int, ...],
                         expected: str, delimiter: str) -> None:
    first = len(rows[0].split(delimiter))
    want = (first,) if first in ncols else ncols
    for row, lineno in zip(rows, lines):
        parts = [p.strip() for p in row.split(delimiter)]
        if len(parts) not in want:
            raise DataError(path, f"expected {_ncols_text(want)} columns ({expected}), "
                            f"got {len(parts)}", line=lineno)
        if not _is_int(parts[0]):
            raise DataError(path, f"column 1 is {parts[0]!r}; expected an integer timestamp "
                            "in ns", line=lineno)
        try:
            np.int64(int(parts[0]))
        except OverflowError:
            raise DataError(path, f"timestamp {parts[0]} does not fit in int64 ns",
                            line=lineno) from None
        for j, p in enumerate(parts[1:], 2):
            try:
                float(p)
            except ValueError:
                raise DataError(path, f"column {j} is {p!r}; expected a number ({expected})",
                                line=lineno) from None
    raise DataError(path, f"cannot parse as rows of {_ncols_text(ncols)} numbers ({expected})")

