"""Models shipped inside the package: ``--model euroc`` and ``--model tumvi``.

Each shipped model is an ordinary model directory (``lbdu train`` output) under
``lbdu_gtsam/pretrained/NAME/``, with ``reference.json``: the numbers it gave on one
test sequence when it was shipped (:func:`record_reference`: the open-loop AOE and the
means of its accel and noise stages), which ``tests/test_pretrained.py`` reproduces to
1e-6. Its ``config.json`` ``meta.provenance`` records how it was trained
(:func:`provenance`: command, commit, split, preset, seed, checksums of the training
data and of the weights).

Every command that takes ``--model`` accepts a shipped name or a directory
(:func:`resolve_model`); a directory of that name in the working directory wins,
as a path always does.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError

ROOT = Path(__file__).parent / "pretrained"
NAMES = ("euroc", "tumvi")
REFERENCE = "reference.json"


def shipped() -> list[str]:
    """The names whose model directory this install holds."""
    return [n for n in NAMES if (ROOT / n / "config.json").is_file()]


def resolve_model(arg: str | Path | None) -> Path | None:
    """``arg`` as a model directory: an existing path as it is, a shipped name as its
    package directory (a DataError if this install lacks it), anything else as a path."""
    if arg is None:
        return None
    path = Path(arg)
    if path.exists() or str(arg) not in NAMES:
        return path
    if str(arg) not in shipped():
        raise DataError("--model", f"no shipped model {arg!r} in this install (shipped: "
                        f"{', '.join(shipped()) or 'none'}); give a model directory")
    return ROOT / str(arg)


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def git_commit() -> str | None:
    """This checkout's commit, ``+dirty`` when tracked files differ; None outside git."""
    from lbdu_gtsam.eval.experiments import git_state

    st = git_state(Path(__file__).parent)
    return None if st["commit"] is None else st["commit"] + ("+dirty" if st["dirty"] else "")


def provenance(seq_dirs: list[Path], preset: str, seed: int) -> dict:
    """How a model was trained: the command line, commit, split (sequence names),
    preset, seed and the SHA-256 of each training sequence's IMU and ground-truth files."""
    files = {}
    for d in seq_dirs:
        for rel in ("mav0/imu0/data.csv", "mav0/state_groundtruth_estimate0/data.csv",
                    "mav0/mocap0/data.csv"):
            if (d / rel).is_file():
                files[f"{d.name}/{rel}"] = sha256(d / rel)
    return {"command": " ".join(["lbdu", *sys.argv[1:]]), "commit": git_commit(),
            "split": [d.name for d in seq_dirs], "preset": preset, "seed": seed,
            "data_sha256": files}


def open_loop_number(model_dir: Path, seq_dir: Path) -> dict:
    """The numbers a shipped model must reproduce on ``seq_dir``: mean and max open-loop
    AOE (deg) of ``lbdu integrate --mode learned`` (the gyro's Linear stage and bias
    ODE), and the sequence means of what its other parts give: the Linear-calibrated
    accelerometer (m/s^2), the accel bias rolled out by the ODE from zero (m/s^2) and
    the uncertainty net's log densities (so a retrained accel or noise stage is caught
    too, not only the gyro)."""
    from lbdu_gtsam.imu_model import (LearnedBiasDynamics, calibrated_imu, learned_noise_psd,
                                      ode_measurements)
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.model_dir import load_model
    from lbdu_gtsam.training.openloop import integrate_mode

    seq = load_sequence(seq_dir)
    model = load_model(model_dir)
    res, _ = integrate_mode(seq, "learned", model)
    imu = calibrated_imu(model, seq.imu)
    mean = (lambda a: [float(x) for x in np.mean(a, axis=0)])
    return {"sequence": seq.name, "mode": "learned", "aoe_mean_deg": float(res["aoe_mean_deg"]),
            "aoe_max_deg": float(res["aoe_max_deg"]),
            "linear_accel_mean_mps2": mean(ode_measurements(model, imu).accel_mps2),
            "ode_accel_bias_mean_mps2": mean(LearnedBiasDynamics(model, imu).trajectory(
                np.zeros(6))[:, 3:]),
            "noise_log_psd_mean": mean(np.log(learned_noise_psd(model, imu)))}


def record_reference(model_dir: Path, seq_dir: Path) -> dict:
    """Write ``reference.json`` (:func:`open_loop_number` and the weights' SHA-256)."""
    from lbdu_gtsam.io.atomic import write_text
    from lbdu_gtsam.model_dir import WEIGHTS

    ref = {**open_loop_number(model_dir, seq_dir),
           "command": f"python -m lbdu_gtsam.pretrained {model_dir.name} {seq_dir.name}",
           "weights_sha256": sha256(model_dir / WEIGHTS), "commit": git_commit()}
    write_text(model_dir / REFERENCE, json.dumps(ref, indent=2) + "\n")
    return ref


def read_reference(model_dir: Path) -> dict:
    try:
        return json.loads((model_dir / REFERENCE).read_text())
    except (OSError, ValueError) as e:
        raise DataError(model_dir / REFERENCE, f"expected the shipped model's reference ({e})"
                        ) from None


if __name__ == "__main__":
    # python -m lbdu_gtsam.pretrained MODEL_DIR SEQ_DIR: record a model's reference.
    print(json.dumps(record_reference(Path(sys.argv[1]), Path(sys.argv[2])), indent=2))
