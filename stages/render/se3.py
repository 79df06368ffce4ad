"""SE(3) exponential map used for the pose increment of :func:`stages.render.render`.

Convention: a twist ``xi = [rho, phi]`` (translation part first, then rotation part,
both in the *camera* frame), ``Exp(xi) = [[R, V rho], [0, 1]]`` with Rodrigues' formula

    R = I + A K + B K^2,   V = I + B K + C K^2,   K = [phi]_x, theta = |phi|,
    A = sin(theta)/theta,  B = (1 - cos(theta))/theta^2,  C = (theta - sin(theta))/theta^3

(Barfoot, "State Estimation for Robotics", 2017, eq. 7.85 / 7.86; Sola et al.,
"A micro Lie theory", 2018, eq. 172-174). Near theta = 0 the Taylor series of A, B, C
are used, so the map and its autograd derivative are exact at ``xi = 0``.
"""
from __future__ import annotations

import torch

__all__ = ["se3_exp", "skew"]

_SMALL_THETA2 = 1e-4  # [rad^2] below this, A, B, C from their Taylor series (error < 1e-14)


def skew(v: torch.Tensor) -> torch.Tensor:
    """[v]_x for v: [3] -> [3, 3]."""
    z = torch.zeros((), dtype=v.dtype, device=v.device)
    return torch.stack(
        [
            torch.stack([z, -v[2], v[1]]),
            torch.stack([v[2], z, -v[0]]),
            torch.stack([-v[1], v[0], z]),
        ]
    )


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Exp of a twist ``xi = [rho, phi]`` ([6]) -> homogeneous transform [4, 4]."""
    rho, phi = xi[:3], xi[3:]
    theta2 = (phi * phi).sum()
    small = theta2 < _SMALL_THETA2
    t2s = torch.where(small, torch.ones_like(theta2), theta2)  # safe for the big branch
    theta = torch.sqrt(t2s)
    a_big = torch.sin(theta) / theta
    b_big = (1.0 - torch.cos(theta)) / t2s
    c_big = (theta - torch.sin(theta)) / (t2s * theta)
    a_small = 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0
    b_small = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
    c_small = 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0
    a = torch.where(small, a_small, a_big)
    b = torch.where(small, b_small, b_big)
    c = torch.where(small, c_small, c_big)
    k = skew(phi)  # [3, 3]
    k2 = k @ k
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    rot = eye + a * k + b * k2  # [3, 3]
    v = eye + b * k + c * k2  # [3, 3]
    top = torch.cat([rot, (v @ rho)[:, None]], dim=1)  # [3, 4]
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom], dim=0)  # [4, 4]
