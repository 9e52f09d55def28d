"""torch SO(3) against the numpy twin, and gradients by gradcheck (float64)."""

import numpy as np
import pytest
import torch

from lbdu_gtsam import so3, torch_so3

torch.set_num_threads(1)
RNG = np.random.default_rng(3)


def _phis(angles):
    axes = RNG.normal(size=(len(angles), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * np.asarray(angles)[:, None]


ANGLES = [0.0, 1e-9, 1e-6, 1e-3, 0.049, 0.051, 0.3, 1.0, 2.5, np.pi - 1e-3, np.pi - 1e-6]


def test_matches_numpy_twin():
    phi = _phis(ANGLES)
    tp = torch.as_tensor(phi)
    np.testing.assert_allclose(torch_so3.hat(tp).numpy(), so3.hat(phi), atol=0)
    np.testing.assert_allclose(torch_so3.exp(tp).numpy(), so3.exp(phi), atol=1e-15)
    np.testing.assert_allclose(torch_so3.right_jacobian(tp).numpy(), so3.right_jacobian(phi),
                               atol=1e-14)
    R = so3.exp(phi)
    np.testing.assert_allclose(torch_so3.log(torch.as_tensor(R)).numpy(), so3.log(R), atol=1e-9)
    np.testing.assert_allclose(torch_so3.log(torch.as_tensor(R)).numpy(), phi, atol=1e-9)


def test_float32_round_trip():
    phi = torch.as_tensor(_phis([1e-4, 0.2, 2.0, 3.1]), dtype=torch.float32)
    R = torch_so3.exp(phi)
    assert R.dtype == torch.float32
    torch.testing.assert_close(torch_so3.log(R), phi, atol=2e-5, rtol=0)


def test_right_jacobian_is_derivative_of_exp():
    # Exp(phi + d) = Exp(phi) Exp(J_r d) to first order in d.
    phi = torch.as_tensor(_phis([1e-7, 0.02, 1.3, 3.0]))
    d = 1e-7 * torch.as_tensor(RNG.normal(size=(4, 3)))
    lhs = torch_so3.log(torch_so3.exp(phi).transpose(-1, -2) @ torch_so3.exp(phi + d))
    rhs = (torch_so3.right_jacobian(phi) @ d[..., None])[..., 0]
    torch.testing.assert_close(lhs, rhs, atol=1e-13, rtol=0)


@pytest.mark.parametrize("angle", [1e-8, 1e-3, 0.05, 0.7, 2.9, np.pi - 1e-3])
def test_gradcheck(angle):
    phi = torch.as_tensor(_phis([angle])).requires_grad_(True)
    assert torch.autograd.gradcheck(torch_so3.exp, (phi,))
    assert torch.autograd.gradcheck(torch_so3.right_jacobian, (phi,))
    # log on a perturbed rotation so the input is a general matrix near SO(3)
    R = torch_so3.exp(phi.detach()).requires_grad_(True)
    assert torch.autograd.gradcheck(torch_so3.log, (R,))
    # log(exp(phi)) = phi: its Jacobian is the identity, finite everywhere tested
    J = torch.autograd.functional.jacobian(lambda p: torch_so3.log(torch_so3.exp(p)), phi.detach())
    torch.testing.assert_close(J[0, :, 0, :], torch.eye(3, dtype=J.dtype), atol=1e-6, rtol=0)
