"""Camera geometry: quaternions, the VGGT pose encoding, back-projection, alignment, trajectories.

Submodules: ``quaternions`` (w,x,y,z everywhere), ``pose_encoding`` (the one x,y,z,w boundary),
``backproject`` (integer pixel grid, camera-space Gaussians to the world), ``alignment``
(two-stream camera alignment, Umeyama, ATE) and ``trajectory``.
"""

from .alignment import AlignmentResult, ATEResult, align_cameras, align_pose_encodings, ate, umeyama_sim3
from .backproject import camera_gaussians_to_world, depth_to_camera_points, pixel_grid, unproject_depth
from .pose_encoding import (
    camera_centers,
    camera_quats_from_pose_encoding,
    cameras_to_pose_encoding,
    extrinsics_to_4x4,
    invert_extrinsics,
    pose_encoding_to_cameras,
)
from .quaternions import (
    matrix_to_quat,
    quat_angle,
    quat_canonical,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_slerp,
    quat_to_matrix,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)

__all__ = [
    "ATEResult",
    "AlignmentResult",
    "align_cameras",
    "align_pose_encodings",
    "ate",
    "camera_centers",
    "camera_gaussians_to_world",
    "camera_quats_from_pose_encoding",
    "cameras_to_pose_encoding",
    "depth_to_camera_points",
    "extrinsics_to_4x4",
    "invert_extrinsics",
    "matrix_to_quat",
    "pixel_grid",
    "pose_encoding_to_cameras",
    "quat_angle",
    "quat_canonical",
    "quat_conjugate",
    "quat_multiply",
    "quat_normalize",
    "quat_slerp",
    "quat_to_matrix",
    "umeyama_sim3",
    "unproject_depth",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
]
