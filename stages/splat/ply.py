"""The map as a standard 3DGS PLY: the vertex properties the original 3DGS code writes
(graphdeco-inria/gaussian-splatting ``GaussianModel.save_ply``) and common viewers and
gsplat's exporters read: x y z, nx ny nz, f_dc_0..2, opacity (logit), scale_0..2 (log),
rot_0..3 (w x y z). Isotropic: the one log-scale repeated three times, identity rotation.
SH degree 0, so there are no f_rest_* properties.
"""
from __future__ import annotations

import numpy as np

from storage.errors import StageError

PLY_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                  "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")


def to_ply_fields(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Map arrays (means [N,3], log_scales [N,1], opacity_logits [N,1], sh_dc [N,3]) -> PLY fields."""
    m = np.asarray(arrays["means"], np.float32)
    n = len(m)
    ls = np.asarray(arrays["log_scales"], np.float32).reshape(n)
    op = np.asarray(arrays["opacity_logits"], np.float32).reshape(n)
    dc = np.asarray(arrays["sh_dc"], np.float32).reshape(n, 3)
    z = np.zeros(n, np.float32)
    return {"x": m[:, 0], "y": m[:, 1], "z": m[:, 2], "nx": z, "ny": z, "nz": z,
            "f_dc_0": dc[:, 0], "f_dc_1": dc[:, 1], "f_dc_2": dc[:, 2], "opacity": op,
            "scale_0": ls, "scale_1": ls, "scale_2": ls,
            "rot_0": np.ones(n, np.float32), "rot_1": z, "rot_2": z, "rot_3": z}


def from_ply_fields(fields: dict[str, np.ndarray], source: str = "PLY") -> dict[str, np.ndarray]:
    """PLY fields -> map arrays. Anisotropic scales are made isotropic by their geometric mean."""
    missing = [k for k in ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0") if k not in fields]
    if missing:
        raise StageError(f"{source} is not a 3DGS PLY: vertex properties {missing} are missing "
                         f"(expected {', '.join(PLY_PROPERTIES)})")
    scales = [np.asarray(fields[k], np.float64) for k in ("scale_0", "scale_1", "scale_2") if k in fields]
    return {"means": np.stack([fields["x"], fields["y"], fields["z"]], 1).astype(np.float32),
            "log_scales": np.mean(scales, axis=0).astype(np.float32)[:, None],
            "opacity_logits": np.asarray(fields["opacity"], np.float32)[:, None],
            "sh_dc": np.stack([fields["f_dc_0"], fields["f_dc_1"], fields["f_dc_2"]], 1).astype(np.float32)}
