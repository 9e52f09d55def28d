"""Fuzzing the readers and ``lbdu eval`` with mutated copies of real shared files (issue 16).

Each test takes a small slice of a real EuRoC / TUM file, applies a few random mutations
(a field replaced by a hostile token, lines deleted, duplicated or swapped, bytes
inserted, flipped or cut off) and reads the result. The property: the input either
loads, with every number finite, or fails with the project's one-line
:class:`DataError`; nothing else escapes, nothing hangs (the deadline). The issue's
cases are the ``@example`` seeds. Bounded: a few hundred examples in all, well under a
minute on a 2-core box, no example database (CI runs are reproducible with
``derandomize``).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from lbdu_gtsam.cli import main
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.io.asl import load_groundtruth, read_imu_csv
from lbdu_gtsam.io.calib import (read_asl_camera_yaml, read_asl_imu_yaml, read_kalibr_camchain,
                                 read_kalibr_imu)
from lbdu_gtsam.io.tum import read_tum

# LBDU_FUZZ_EXAMPLES=2000 explores further (random seeds then) than the fixed CI set.
EXAMPLES = int(os.environ.get("LBDU_FUZZ_EXAMPLES", "40"))
FUZZ = settings(max_examples=EXAMPLES, deadline=2000, derandomize=EXAMPLES <= 40, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# Tokens a careless export, a unit mix-up or a broken disk puts into a field.
TOKENS = ["nan", "NaN", "inf", "-inf", "1e300", "-1e300", "1e400", "1e-400", "1e5", "0", "-0",
          "", " ", "abc", "0x1F", "1_000", "9" * 40, "1.5.3", "+", "-", "１２", "1e", "e5",
          "[", "]", "{", "}", "[]", "{}", "~", "null", "true", ".nan", ".inf", "-.inf",
          "*a", "&a", "!!python/object/apply:os.system ['true']", "!!binary AA==", "'", '"',
          "[1, 2", "[[1, 2], [3]]", "10" + "0" * 400, "\t", "#", ",", ",,", ":", "- x",
          "%YAML:1.0", "\x00", "\ufeff", "é"]

MUTATION = st.one_of(
    st.tuples(st.just("field"), st.integers(0, 10 ** 6), st.integers(0, 40),
              st.sampled_from(TOKENS)),
    st.tuples(st.just("delete"), st.integers(0, 10 ** 6)),
    st.tuples(st.just("duplicate"), st.integers(0, 10 ** 6)),
    st.tuples(st.just("swap"), st.integers(0, 10 ** 6), st.integers(0, 10 ** 6)),
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0)),
    st.tuples(st.just("insert"), st.floats(0.0, 1.0), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("flip"), st.floats(0.0, 1.0), st.integers(0, 255)),
)
MUTATIONS = st.lists(MUTATION, min_size=1, max_size=4)


def _replace_field(line: str, k: int, token: str) -> str:
    """Replace the k-th comma/space/colon-separated piece of ``line`` by ``token``."""
    import re

    pieces = re.split(r"([,\s:]+)", line)
    idx = [i for i, p in enumerate(pieces) if p and not re.fullmatch(r"[,\s:]+", p)]
    if not idx:
        return line + token
    pieces[idx[k % len(idx)]] = token
    return "".join(pieces)


def mutate(data: bytes, ops: list[tuple]) -> bytes:
    for op in ops:
        kind = op[0]
        if kind in ("field", "delete", "duplicate", "swap"):
            lines = data.decode("utf-8", "replace").split("\n")
            i = op[1] % len(lines)
            if kind == "field":
                lines[i] = _replace_field(lines[i], op[2], op[3])
            elif kind == "delete":
                del lines[i]
            elif kind == "duplicate":
                lines.insert(i, lines[i])
            else:
                j = op[2] % len(lines)
                lines[i], lines[j] = lines[j], lines[i]
            data = "\n".join(lines).encode("utf-8")
            continue
        pos = int(op[1] * len(data))
        if kind == "truncate":
            data = data[:pos]
        elif kind == "insert":
            data = data[:pos] + op[2] + data[pos:]
        elif data:
            pos = min(pos, len(data) - 1)
            data = data[:pos] + bytes([op[2]]) + data[pos + 1:]
    return data


def _finite(obj) -> None:
    """Every float array of a reader's result is finite."""
    for name, v in (vars(obj).items() if hasattr(obj, "__dict__") else enumerate(obj)):
        if isinstance(v, np.ndarray) and v.dtype.kind == "f":
            assert np.all(np.isfinite(v)), f"non-finite {name}"
        elif isinstance(v, float):
            assert math.isfinite(v), f"non-finite {name}"


def loads_or_data_error(read, data: bytes, name: str):
    """``read(path)`` on ``data`` written as ``name``: the result, or None on a DataError."""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_bytes(data)
        try:
            out = read(path)
        except DataError as e:
            assert "\n" not in str(e) and str(path.name) in str(e), str(e)
            return None
    return out


class Slices(dict):
    """File name -> bytes; a short repr keeps hypothesis' failure reports readable."""

    def __repr__(self) -> str:
        return f"<slices of real files: {', '.join(self)}>"


@pytest.fixture(scope="module")
def real(euroc_root) -> Slices:
    """Small slices of real shared files (header and the first rows)."""
    def head(path: Path, n: int) -> bytes:
        return b"".join(path.read_bytes().splitlines(keepends=True)[:n])

    mh04 = euroc_root / "MH_04_difficult" / "mav0"
    v101 = euroc_root / "V1_01_easy" / "mav0"
    return Slices({
        "imu": head(mh04 / "imu0" / "data.csv", 25),
        "gt": head(mh04 / "state_groundtruth_estimate0" / "data.csv", 25),
        "tum": head(v101 / "state_groundtruth_estimate0" / "groundtruth.tum.txt", 25),
        "cam_yaml": (mh04 / "cam0" / "sensor.yaml").read_bytes(),
        "imu_yaml": (mh04 / "imu0" / "sensor.yaml").read_bytes(),
        "camchain": (euroc_root / "kalibr_imucam_chain.yaml").read_bytes(),
        "imuchain": (euroc_root / "kalibr_imu_chain.yaml").read_bytes(),
    })


# --- the cases as seeds ---------------------------------------------------------------
ACCEL_1E300 = [("field", 1, 4, "1e300")]            # an accel value of 1e300
GYRO_1E5 = [("field", 1, 1, "1e5")]                 # a gyro value of 1e5 rad/s
NAN_FIELD = [("field", 3, 2, "nan")]
OVERFLOW = [("field", 2, 3, "1e400")]
TRUNCATED = [("truncate", 0.5)]
HUGE_INT = [("field", 5, 0, "10" + "0" * 400)]
NOT_UTF8 = [("insert", 0.0, b"\x80")]              # a byte no text file has


@FUZZ
@given(ops=MUTATIONS)
@example(ops=ACCEL_1E300)
@example(ops=GYRO_1E5)
@example(ops=NAN_FIELD)
@example(ops=OVERFLOW)
@example(ops=TRUNCATED)
@example(ops=HUGE_INT)
@example(ops=NOT_UTF8)
def test_imu_csv(real, ops):
    imu = loads_or_data_error(read_imu_csv, mutate(real["imu"], ops), "data.csv")
    if imu is not None:
        _finite(imu)
        assert np.all(np.diff(imu.t_ns) > 0)


@FUZZ
@given(ops=MUTATIONS)
@example(ops=NAN_FIELD)
@example(ops=OVERFLOW)
@example(ops=TRUNCATED)
@example(ops=NOT_UTF8)
@example(ops=[("field", 2, 4, "0"), ("field", 2, 5, "0"), ("field", 2, 6, "0"),
              ("field", 2, 7, "0")])                # a zero quaternion
def test_groundtruth_csv(real, ops):
    gt = loads_or_data_error(load_groundtruth, mutate(real["gt"], ops), "data.csv")
    if gt is not None:
        _finite(gt)
        np.testing.assert_allclose(np.linalg.norm(gt.q_WB_wxyz, axis=1), 1.0, atol=1e-9)


@FUZZ
@given(ops=MUTATIONS)
@example(ops=NAN_FIELD)
@example(ops=TRUNCATED)
@example(ops=[("field", 1, 0, "1403715274")])      # a repeated stamp
@example(ops=[("field", 3, 0, "1e400")])
@example(ops=NOT_UTF8)
def test_tum(real, ops):
    tum = loads_or_data_error(read_tum, mutate(real["tum"], ops), "traj.tum")
    if tum is not None:
        _finite(tum)


YAML_SEEDS = [[("field", 16, 1, "1e400")], [("field", 17, 1, "[752]")], [("truncate", 0.3)],
              [("field", 9, 2, "10" + "0" * 400)], [("field", 19, 1, "[[1, 2], [3]]")],
              [("field", 20, 1, "[radtan]")], [("field", 18, 1, "{}")], NOT_UTF8]


def _yaml_test(read, key: str, name: str, seeds: list):
    @FUZZ
    @given(ops=MUTATIONS)
    def test(real, ops):
        out = loads_or_data_error(read, mutate(real[key], ops), name)
        if out is not None:
            _finite(out if not isinstance(out, tuple) else out[0])
    for seed in YAML_SEEDS + seeds:
        test = example(ops=seed)(test)
    return test


# Each file's own lines: its distortion model, a matrix row, intrinsics, a noise density.
test_camera_sensor_yaml = _yaml_test(read_asl_camera_yaml, "cam_yaml", "sensor.yaml", [])
test_imu_sensor_yaml = _yaml_test(read_asl_imu_yaml, "imu_yaml", "sensor.yaml", [])
test_kalibr_camchain = _yaml_test(read_kalibr_camchain, "camchain", "camchain.yaml",
                                  [[("field", 11, 1, "[radtan]")], [("field", 4, 2, "1e400")],
                                   [("field", 12, 1, "10" + "0" * 400)]])
test_kalibr_imu = _yaml_test(read_kalibr_imu, "imuchain", "imu.yaml",
                             [[("field", 8, 1, "[752]")], [("field", 9, 1, "10" + "0" * 400)]])


@pytest.fixture(scope="module")
def eval_pair(real) -> Slices:
    """A TUM estimate (the 200 Hz MH_04 ground truth as TUM, every 2nd pose) and its GT csv."""
    gt = load_groundtruth_bytes(real["gt"])
    lines = ["# t x y z qx qy qz qw"]
    for t, p, q in zip(gt.t_ns[::2], gt.p_WB[::2], gt.q_WB_wxyz[::2]):
        lines.append(f"{t // 10**9}.{t % 10**9:09d} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                     f"{q[1]:.6f} {q[2]:.6f} {q[3]:.6f} {q[0]:.6f}")
    return Slices(est="\n".join(lines).encode() + b"\n", gt=real["gt"])


def load_groundtruth_bytes(data: bytes):
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "gt.csv").write_bytes(data)
        return load_groundtruth(Path(d) / "gt.csv")


@FUZZ
@given(ops=MUTATIONS, which=st.sampled_from(["est", "gt"]))
@example(ops=[("delete", 5)] * 9, which="est")       # eval on a few poses
@example(ops=NAN_FIELD, which="est")
@example(ops=NOT_UTF8, which="est")
@example(ops=TRUNCATED, which="gt")
def test_lbdu_eval(eval_pair, ops, which):
    est, gt = eval_pair["est"], eval_pair["gt"]
    if which == "est":
        est = mutate(est, ops)
    else:
        gt = mutate(gt, ops)
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "est.tum").write_bytes(est)
        (Path(d) / "gt.csv").write_bytes(gt)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(["eval", str(Path(d) / "est.tum"), str(Path(d) / "gt.csv"), "--json",
                       "--delta", "0.05"])
    assert rc in (0, 2), (rc, err.getvalue())
    if rc == 2:
        assert len(err.getvalue().strip().splitlines()) == 1, err.getvalue()
        return
    doc = json.loads(out.getvalue())
    for k in ("ape_m", "aoe_deg"):
        assert math.isfinite(doc[k]), (k, doc[k])
