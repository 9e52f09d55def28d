"""First-estimate Jacobians (FEJ): numeric derivatives at the first estimates, and the
four unobservable directions (global position, yaw) of the linearized system."""

from __future__ import annotations

import numpy as np

from lbdu_gtsam import so3
from lbdu_gtsam.msckf import update as upd
from lbdu_gtsam.msckf.propagation import G_W, NB, integrate_nav, transition, transition_fej
from lbdu_gtsam.msckf.state import MsckfState
from lbdu_gtsam.types import GRAVITY_MPS2

DT = 0.005


def _imu(rng, n):
    """Bias-corrected body rates (rad/s) and specific forces (m/s^2) of a moving body."""
    t = np.arange(n) * DT
    w = np.c_[0.6 * np.sin(2.0 * t + 0.3), 0.4 * np.cos(1.5 * t), 0.8 * np.sin(t + 1.0)]
    a = np.c_[1.5 * np.sin(1.7 * t), np.cos(2.3 * t), 0.5 * np.sin(t)] + [0, 0, GRAVITY_MPS2]
    return w + rng.normal(0, 0.05, (n, 3)), a + rng.normal(0, 0.2, (n, 3))


def _null_space(R, v, p):
    """(15,4) unobservable directions at ``(R, v, p)`` for the error ``[dtheta, dv, dp, db]``:
    translation (3) and the yaw about gravity."""
    g = -G_W / GRAVITY_MPS2
    N = np.zeros((NB, 4))
    N[6:9, :3] = np.eye(3)
    N[0:3, 3] = R.T @ g
    N[3:6, 3] = -so3.hat(v) @ g
    N[6:9, 3] = -so3.hat(p) @ g
    return N


def _start(rng):
    return so3.exp(rng.normal(0, 0.5, 3)), rng.normal(0, 1.0, 3), rng.normal(0, 1.0, 3)


def test_fej_transition_is_the_step_jacobian_at_the_first_estimate():
    """Started at the first estimate, the attitude column is the exact Jacobian of the
    zero-order-hold step (finite differences of ``integrate_nav``)."""
    rng = np.random.default_rng(0)
    R0, v0, p0 = _start(rng)
    w, a = _imu(rng, 1)
    dt = np.array([DT])

    def step(dx):
        R, v, p = integrate_nav(R0 @ so3.exp(dx[:3]), v0 + dx[3:6], p0 + dx[6:9], w, a, dt)
        return R[-1], v[-1], p[-1]

    R1, v1, p1 = step(np.zeros(9))
    J = np.zeros((9, 9))
    for j in range(9):   # central differences
        d = np.zeros(9)
        d[j] = 1e-6
        (Rp, vp, pp), (Rm, vm, pm) = step(d), step(-d)
        J[:, j] = np.r_[so3.log(R1.T @ Rp) - so3.log(R1.T @ Rm), vp - vm, pp - pm] / 2e-6
    Phi = transition_fej(R0[None], v0[None], p0[None], R1[None], v1[None], p1[None], w, a,
                         np.zeros((1, 6, 6)), dt)[0]
    np.testing.assert_allclose(Phi[:9, :9], J, atol=1e-9)
    # The series transition differs from it at second order only, on the attitude column.
    Phi_s = transition(R0[None], w, a, np.zeros((1, 6, 6)), dt)[0]
    np.testing.assert_allclose(Phi[:, 3:], Phi_s[:, 3:], atol=1e-15)
    assert 1e-7 < np.abs(Phi[:9, :3] - Phi_s[:9, :3]).max() < 1e-3


def test_fej_transition_carries_the_null_space_across_a_correction():
    """After an update moved the mean off the first estimate (where the previous step
    ended and the clone's Jacobians are taken), FEJ maps ``N(first)`` onto ``N(end)``
    exactly; the transition at the corrected mean does not."""
    rng = np.random.default_rng(1)
    R_f, v_f, p_f = _start(rng)
    R_c, v_c, p_c = R_f @ so3.exp(rng.normal(0, 0.02, 3)), v_f + 0.05, p_f - 0.03
    w, a = _imu(rng, 10)
    dt = np.full(10, DT)
    R, v, p = integrate_nav(R_c, v_c, p_c, w, a, dt)
    st = MsckfState(R_c, v_c, p_c, np.zeros(6), np.eye(NB), fej=True, fej_nav=(R_f, v_f, p_f))
    F_bb = np.zeros((10, 6, 6))
    total = np.eye(NB)
    for F in st.transition(R, v, p, w, a, F_bb, dt):
        total = F @ total
    N_end = _null_space(R[-1], v[-1], p[-1])
    np.testing.assert_allclose(total @ _null_space(R_f, v_f, p_f), N_end, atol=1e-12)
    np.testing.assert_allclose(st.fej_nav[1], v[-1], atol=0)   # the end: the next first estimate
    plain = np.eye(NB)
    for F in transition(R[:-1], w, a, F_bb, dt):
        plain = F @ plain
    assert np.abs(plain @ _null_space(R_f, v_f, p_f) - N_end).max() > 1e-2


def test_fej_feature_jacobians_are_numeric_at_the_first_estimates():
    """Residual at the estimate, Jacobians at the first estimates (finite differences of
    the projection there)."""
    rng = np.random.default_rng(2)
    m = 4
    R_lin = so3.exp(rng.normal(0, 0.2, (m, 3)))
    p_lin = np.c_[np.linspace(0, 0.4, m), rng.normal(0, 0.05, (m, 2))]
    R_est = R_lin @ so3.exp(rng.normal(0, 0.03, (m, 3)))
    p_est = p_lin + rng.normal(0, 0.03, (m, 3))
    T_BC = np.eye(4)
    T_BC[:3, 3] = [0.05, -0.02, 0.01]
    p_W = np.array([[0.3, -0.2, 4.0]])
    xy = rng.normal(0, 0.1, (1, m, 2))

    def z(R, p):
        return xy[0].ravel() - upd.feature_jacobians(R[None], p[None], T_BC, p_W, xy)[0][0]

    r, H_x, H_f, ok = upd.feature_jacobians(R_est[None], p_est[None], T_BC, p_W, xy,
                                            lin=(R_lin[None], p_lin[None]))
    assert ok[0]
    np.testing.assert_allclose(r[0], xy[0].ravel() - z(R_est, p_est), atol=1e-15)
    z0, eps = z(R_lin, p_lin), 1e-6
    for i in range(m):
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            R, p = R_lin.copy(), p_lin.copy()
            R[i] = R[i] @ so3.exp(d[:3])
            p[i] = p[i] + d[3:]
            num = (z(R, p) - z0) / eps
            np.testing.assert_allclose(num[2 * i:2 * i + 2], H_x[0, i, :, j], atol=2e-6)
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        num = (xy[0].ravel() - upd.feature_jacobians(R_lin[None], p_lin[None], T_BC,
                                                     p_W + d, xy)[0][0] - z0) / eps
        np.testing.assert_allclose(num, H_f[0, :, j], atol=2e-6)


def _observability(fej: bool, seed: int = 3, clones: int = 8, landmarks: int = 6,
                   steps: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """The observability matrix ``O`` (rows: every landmark in every clone; columns: the
    IMU error at the first clone, then the landmarks) of a window run through
    :class:`MsckfState` as the filter runs it, every state corrected by a random update
    after each clone; and the null space ``N`` it should have (at the first estimates)."""
    rng = np.random.default_rng(seed)
    R0, v0 = so3.exp(np.array([0.1, -0.2, 0.3])), np.array([0.5, -0.3, 0.1])
    st = MsckfState(R0, v0, np.zeros(3), np.zeros(6), np.eye(NB), fej=fej)
    T_BC = np.eye(4)
    T_BC[:3, :3] = R0.T      # the camera looks along world +z from the first pose
    p_L = rng.normal(0, 1.0, (landmarks, 3)) + [0.0, 0.0, 5.0]
    Phi = [np.eye(NB)]
    N0 = _null_space(R0, v0, np.zeros(3))
    for k in range(clones):
        if k:
            w, a = _imu(rng, steps)
            dt = np.full(steps, DT)
            R, v, p = integrate_nav(st.R_WB, st.v_WB, st.p_WB, w, a, dt)
            for F in st.transition(R, v, p, w, a, np.zeros((steps, 6, 6)), dt):
                Phi[-1] = F @ Phi[-1]
            st.R_WB, st.v_WB, st.p_WB = R[-1], v[-1], p[-1]
        st.augment(k)
        Phi.append(Phi[-1].copy())
        st.boxplus(rng.normal(0, 0.01, st.dim))
    idx = np.tile(np.arange(clones), (landmarks, 1))
    lin = st.linearization_poses(idx)
    _, H_x, H_f, ok = upd.feature_jacobians(st.clone_R_WB[idx], st.clone_p_WB[idx], T_BC, p_L,
                                            np.zeros((landmarks, clones, 2)), lin=lin)
    assert ok.all()
    O = np.zeros((landmarks, clones, 2, NB + 3 * landmarks))
    for l in range(landmarks):
        for k in range(clones):
            H_imu = np.zeros((2, NB))
            H_imu[:, 0:3], H_imu[:, 6:9] = H_x[l, k, :, :3], H_x[l, k, :, 3:]
            O[l, k, :, :NB] = H_imu @ Phi[k]
            O[l, k, :, NB + 3 * l:NB + 3 * l + 3] = H_f[l, 2 * k:2 * k + 2]
    g = -G_W / GRAVITY_MPS2
    N_L = np.concatenate([np.tile(np.eye(3), (landmarks, 1)),
                          (-so3.hat(p_L) @ g).reshape(-1, 1)], axis=1)
    return O.reshape(-1, NB + 3 * landmarks), np.concatenate([N0, N_L])


def test_fej_keeps_four_unobservable_directions_and_without_it_fewer():
    for fej, dim in ((True, 4), (False, 3)):
        O, N = _observability(fej)
        s = np.linalg.svd(O, compute_uv=False)
        assert int(np.sum(s < 1e-9 * s[0])) == dim, (fej, s[-6:] / s[0])
        # The next singular value is far above round-off: what is observable stays so.
        assert s[-dim - 1] > 1e-6 * s[0]
        if fej:
            np.testing.assert_allclose(O @ N, 0.0, atol=1e-9 * s[0])


def _filter_errors(s, fej: bool, sigma_px: float):
    """The MSCKF's (M,15) errors on ``msckf_synth`` data from the true start."""
    from lbdu_gtsam.estimator import EstimationProblem, InitialState
    from lbdu_gtsam.imu_model import bind_raw
    from lbdu_gtsam.msckf import MsckfOptions, run_msckf
    from lbdu_gtsam.options import CameraOptions, EstimatorOptions

    x0 = InitialState(int(s.seq.imu.t_ns[0]), s.R_WB[0], s.v_WB[0], s.p_WB[0], s.b[0])
    opts = EstimatorOptions(msckf=MsckfOptions(fej=fej), camera=CameraOptions(sigma_px=sigma_px))
    raw = bind_raw(s.seq.imu, s.seq.noise, "zoh")  # msckf_synth's scheme
    res = run_msckf(EstimationProblem(s.seq, raw, s.tracks, x0, opts))
    k = np.searchsorted(s.seq.imu.t_ns, res.t_ns)
    R = so3.quat_to_matrix(res.q_WB_wxyz)
    return res, np.c_[so3.log(np.swapaxes(R, 1, 2) @ s.R_WB[k]), s.p_WB[k] - res.p_WB]


def test_filter_with_fej_tracks_noise_free_data_exactly_and_noisy_data_as_well():
    """On data the filter models exactly (``msckf_synth``), FEJ changes nothing where the
    estimate is the truth; with noise it tracks as well as without (here 10 s)."""
    import msckf_synth

    s = msckf_synth.make(5.0, seed=3, sigma_px=0.0, imu_noise=False, n_landmarks=400)
    res, e = _filter_errors(s, True, 0.1)
    assert res.diagnostics["features_used"] > 100 and np.abs(e).max() < 1e-9
    s = msckf_synth.make(10.0, seed=4, sigma_px=1.0, n_landmarks=600)
    pos = {fej: np.sqrt(np.mean(np.sum(_filter_errors(s, fej, 1.0)[1][:, 3:] ** 2, 1)))
           for fej in (False, True)}
    assert pos[True] < 0.1 and pos[True] < 1.5 * pos[False], pos
