"""TUM trajectory files: ``t[s] x y z qx qy qz qw`` per line, which evo reads."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.atomic import atomic_path
from lbdu_gtsam.io.csv_table import read_text
from lbdu_gtsam.types import GroundTruth, check_increasing, decimal_seconds_to_ns


def _ns_to_str(t_ns: int) -> str:
    # Exact decimal from the integer stamp; float formatting would lose the ns.
    sign = "-" if t_ns < 0 else ""
    t_ns = abs(int(t_ns))
    return f"{sign}{t_ns // 1_000_000_000}.{t_ns % 1_000_000_000:09d}"


def write_tum(path: str | Path, t_ns: np.ndarray, p_WB: np.ndarray, q_WB_wxyz: np.ndarray) -> None:
    """Write poses in TUM order (quaternion ``xyzw``), stamps exact to the ns (atomically)."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write("# timestamp[s] tx ty tz qx qy qz qw\n")
        for t, p, q in zip(t_ns, p_WB, q_WB_wxyz):
            f.write(f"{_ns_to_str(int(t))} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                    f"{q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}\n")


def read_tum(path: str | Path) -> GroundTruth:
    """Read a TUM trajectory; rows must be 8 finite numbers with increasing stamps."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found (expected a TUM trajectory: t x y z qx qy qz qw)")
    t_ns, rows, lines = [], [], []
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise DataError(path, f"expected 8 columns (t x y z qx qy qz qw), got {len(parts)}",
                            line=lineno)
        try:
            t = decimal_seconds_to_ns(parts[0])
            vals = [float(x) for x in parts[1:]]
        except ValueError:
            raise DataError(path, f"expected numbers, got {line[:80]!r}", line=lineno) from None
        if not np.all(np.isfinite(vals)):
            raise DataError(path, "NaN or inf value", line=lineno)
        t_ns.append(t)
        rows.append(vals)
        lines.append(lineno)
    if not rows:
        raise DataError(path, "no poses (empty file)")
    t_ns = np.asarray(t_ns, dtype=np.int64)
    lines = np.asarray(lines)
    check_increasing(path, t_ns, lines=lines)
    a = np.asarray(rows)
    q_wxyz = so3.normalize_quat(np.c_[a[:, 6], a[:, 3:6]], path, lines=lines)
    return GroundTruth(t_ns, a[:, :3], q_wxyz)
