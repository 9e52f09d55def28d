"""The two pictures of a run: ``lbdu run`` writes them, ``lbdu eval --plot`` too."""

from __future__ import annotations

import numpy as np
import pytest

from lbdu_gtsam import so3
from lbdu_gtsam.cli import main
from lbdu_gtsam.eval.run_figures import axis_errors, run_view
from lbdu_gtsam.io.tum import write_tum
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.types import GroundTruth

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "seq"
    simulate(out, duration_s=10.0, seed=5)
    return out


def _is_png(path) -> bool:
    return path.stat().st_size > 1000 and path.read_bytes()[:8] == PNG_MAGIC


def test_lbdu_run_writes_both_figures(sim_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--estimator", "msckf", "--data", str(sim_dir), "--duration", "6",
                 "--outage", "2:2", "--out", str(out)]) == 0
    for name in ("trajectory.png", "errors.png"):
        assert _is_png(out / name), name


def test_lbdu_eval_plot_writes_both_figures_and_refuses_other_types(sim_dir, tmp_path, capsys):
    from lbdu_gtsam.io.asl import load_groundtruth

    gt = load_groundtruth(sim_dir)
    idx = np.arange(0, len(gt), 10)
    est = tmp_path / "est.tum"
    write_tum(est, gt.t_ns[idx], gt.p_WB[idx] + 0.01, gt.q_WB_wxyz[idx])
    png = tmp_path / "plots" / "est.png"
    assert main(["eval", str(est), str(sim_dir), "--plot", str(png)]) == 0
    assert _is_png(png) and _is_png(tmp_path / "plots" / "est_errors.png")
    assert "est_errors.png" in capsys.readouterr().err
    assert main(["eval", str(est), str(sim_dir), "--plot", str(tmp_path / "x.pdf")]) == 2
    assert "--plot" in capsys.readouterr().err


def _gt(n: int = 50) -> GroundTruth:
    t = np.arange(n, dtype=np.int64) * 50_000_000
    s = np.linspace(0.0, 3.0, n)
    p = np.c_[np.cos(s), np.sin(s), 0.1 * s]
    R = so3.exp(np.c_[0.1 * s, -0.05 * s, s])
    return GroundTruth(t, p, so3.quat_from_matrix(R))


def test_errors_are_ground_truth_minus_estimate_in_the_error_state_convention():
    """dp = p_gt - p^, dtheta = Log(R^^T R_gt): an estimate displaced by a known offset
    and rotated by a known right perturbation shows exactly those, unaligned."""
    gt = _gt()
    offset = np.array([0.2, -0.1, 0.05])
    dtheta = np.array([0.01, 0.02, -0.03])
    R_est = gt.R_WB @ so3.exp(-dtheta)  # R_gt = R^ Exp(dtheta)
    est = GroundTruth(gt.t_ns, gt.p_WB - offset, so3.quat_from_matrix(R_est))
    cov = np.tile(np.r_[np.full(6, 1e-4), np.full(3, 4e-4), np.zeros(6)], (len(gt), 1))
    v = run_view(est, gt, cov_diag=cov, align_method="none")
    err = axis_errors(v)
    np.testing.assert_allclose(err[:, 3:], np.tile(offset, (len(gt), 1)), atol=1e-12)
    np.testing.assert_allclose(err[:, :3], np.tile(np.degrees(dtheta), (len(gt), 1)), atol=1e-9)
    # sigma = [theta rad, p m] from the diagonal's first and third blocks
    np.testing.assert_allclose(v.sigma, np.tile(np.r_[np.full(3, 0.01), np.full(3, 0.02)],
                                                (len(gt), 1)))
    # An alignment moves the errors out of the covariance's frame: no band then.
    assert run_view(est, gt, cov_diag=cov, align_method="se3").sigma is None
