"""SE(3) exponential map used for the pose increment of :func:`stages.render.render`.

Convention: a twist ``xi = [rho, phi]`` (translation part first, then rotation part,
both in the *camera* frame), ``Exp(xi) = expm(xi^)`` with the hat

    xi^ = [[ [phi]_x, rho ],
           [   0,      0  ]]

(Barfoot, "State Estimation for Robotics", 2017, eq. 7.82; closed form eq. 7.85/7.86 in
:func:`stages.geometry.se3_exp`). The matrix exponential (``torch.linalg.matrix_exp``,
scaling-and-squaring Taylor/Padé with its own exact backward) is used instead of the
Rodrigues closed form: the same map to float precision, exact at ``xi = 0`` with no
small-angle branch, and 3 autograd nodes instead of ~40 (0.26 ms -> 0.1 ms per
forward+backward, measured; this runs once per pose-refinement iteration).
"""
from __future__ import annotations

import torch

__all__ = ["se3_exp", "se3_hat", "skew"]

# hat as a linear map: vec(xi^) = _HAT @ xi, vec row-major [16]
_HAT = torch.zeros(16, 6, dtype=torch.float64)
_HAT[3, 0] = _HAT[7, 1] = _HAT[11, 2] = 1.0  # rho -> last column
_HAT[6, 3], _HAT[9, 3] = -1.0, 1.0  # phi_x: (1,2) = -x, (2,1) = x
_HAT[2, 4], _HAT[8, 4] = 1.0, -1.0  # phi_y: (0,2) = y, (2,0) = -y
_HAT[1, 5], _HAT[4, 5] = -1.0, 1.0  # phi_z: (0,1) = -z, (1,0) = z
_HAT_BY_KEY: dict = {}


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


def se3_hat(xi: torch.Tensor) -> torch.Tensor:
    """xi^ ([6] -> [4, 4]), differentiable (one matrix-vector product)."""
    key = (xi.dtype, xi.device)
    hat = _HAT_BY_KEY.get(key)
    if hat is None:
        hat = _HAT_BY_KEY[key] = _HAT.to(dtype=xi.dtype, device=xi.device)
    return (hat @ xi).reshape(4, 4)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Exp of a twist ``xi = [rho, phi]`` ([6]) -> homogeneous transform [4, 4]."""
    return torch.linalg.matrix_exp(se3_hat(xi))
