"""TUM trajectory files: ``t[s] x y z qx qy qz qw`` per line, which evo reads."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import GroundTruth


def _ns_to_str(t_ns: int) -> str:
    # Exact decimal from the integer stamp; float formatting would lose the ns.
    sign = "-" if t_ns < 0 else ""
    t_ns = abs(int(t_ns))
    return f"{sign}{t_ns // 1_000_000_000}.{t_ns % 1_000_000_000:09d}"


def _str_to_ns(s: str) -> int:
    """Parse a decimal seconds string to int ns without going through float."""
    s = s.strip()
    if "e" in s.lower():
        return int(round(float(s) * 1e9))
    neg = s.startswith("-")
    s = s.lstrip("+-")
    whole, _, frac = s.partition(".")
    if not (whole or frac) or not (whole or "0").isdigit() or not (frac or "0").isdigit():
        raise ValueError(s)
    frac = (frac + "000000000")[:9]
    ns = int(whole or 0) * 1_000_000_000 + int(frac)
    return -ns if neg else ns


def write_tum(path: str | Path, t_ns: np.ndarray, p_WB: np.ndarray, q_WB_wxyz: np.ndarray) -> None:
    """Write poses in TUM order (quaternion ``xyzw``), stamps exact to the ns."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        f.write("# timestamp[s] tx ty tz qx qy qz qw\n")
        for t, p, q in zip(t_ns, p_WB, q_WB_wxyz):
            f.write(f"{_ns_to_str(int(t))} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                    f"{q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}\n")


def read_tum(path: str | Path) -> GroundTruth:
    """Read a TUM trajectory; rows must be 8 finite numbers with increasing stamps."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found (expected a TUM trajectory: t x y z qx qy qz qw)")
    t_ns, rows = [], []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 8:
                raise DataError(path, f"expected 8 columns (t x y z qx qy qz qw), got {len(parts)}",
                                line=lineno)
            try:
                t = _str_to_ns(parts[0])
                vals = [float(x) for x in parts[1:]]
            except ValueError:
                raise DataError(path, f"expected numbers, got {line[:80]!r}", line=lineno) from None
            if not np.all(np.isfinite(vals)):
                raise DataError(path, "NaN or inf value", line=lineno)
            if t_ns and t <= t_ns[-1]:
                raise DataError(path, f"timestamp {parts[0]} does not increase "
                                "(repeated or going backwards)", line=lineno)
            t_ns.append(t)
            rows.append(vals)
    if not rows:
        raise DataError(path, "no poses (empty file)")
    a = np.asarray(rows)
    q_xyzw = a[:, 3:7]
    norms = np.linalg.norm(q_xyzw, axis=1)
    if np.any(norms < 1e-6):
        raise DataError(path, "zero quaternion", line=None)
    q_wxyz = np.c_[q_xyzw[:, 3], q_xyzw[:, :3]] / norms[:, None]
    return GroundTruth(np.asarray(t_ns, dtype=np.int64), a[:, :3], q_wxyz)
