"""Pure geometry: SE(3) helpers, the rectified stereo camera model, triangulation, fits."""

from core.geometry.camera import StereoCameraModel, StereoFrame
from core.geometry.se3 import (
    R_from_quat_wxyz,
    inv_T,
    make_T,
    quat_wxyz_from_R,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    rotation_angle,
    transform_points,
)

__all__ = [
    "StereoCameraModel",
    "StereoFrame",
    "make_T",
    "inv_T",
    "transform_points",
    "quat_wxyz_from_R",
    "R_from_quat_wxyz",
    "quat_xyzw_to_wxyz",
    "quat_wxyz_to_xyzw",
    "rotation_angle",
]
