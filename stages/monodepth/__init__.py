"""Metric monocular depth (issue 7): Depth Anything V2 fine-tuned on pseudo ground truth made
from the reference sparse cloud; its depth maps initialise new Gaussians.

Modules: ``config`` (MonodepthSection), ``errors`` (DepthError), ``geometry`` (projection,
back-projection, resampling, DVL plane), ``reference`` (COLMAP model / trajectory as arrays),
``align`` (robust scale-shift, densification), ``pseudo_gt`` (per frame), ``model`` (load /
build / save / predict), ``train`` (SiLog fine-tuning), ``metrics`` (AbsRel, δ1).
"""
from stages.monodepth.config import MonodepthSection
from stages.monodepth.errors import DepthError

__all__ = ["MonodepthSection", "DepthError"]
