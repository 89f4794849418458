"""Camera geometry: rigid transforms, projection and VGGT's pose encoding (pure torch functions).

Conventions: OpenCV cameras (x right, y down, z forward), ``cam_from_world`` maps world points to
camera points, ``K`` in pixels, pixel (row i, col j) centred at ``(u, v) = (j, i)``, z-depth.
"""

from z3d.geometry.cameras import (
    as_homogeneous_cam_from_world,
    camera_centers,
    check_rigid_shape,
    invert_rigid,
    pose_vector_12d,
    relative_pose,
    similarity_fit,
    to_homogeneous,
    validate_cam_from_world,
    validate_finite,
    validate_intrinsics,
    validate_rotation,
)
from z3d.geometry.pose_encoding import (
    extri_intri_to_pose_encoding,
    focal_to_fov,
    fov_to_focal,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
)
from z3d.geometry.projection import (
    camera_rays,
    pixel_grid,
    project_points,
    reproject_depth,
    unproject_depth,
)

__all__ = [
    "as_homogeneous_cam_from_world",
    "camera_centers",
    "camera_rays",
    "check_rigid_shape",
    "extri_intri_to_pose_encoding",
    "focal_to_fov",
    "fov_to_focal",
    "invert_rigid",
    "mat_to_quat",
    "pixel_grid",
    "pose_encoding_to_extri_intri",
    "pose_vector_12d",
    "project_points",
    "quat_to_mat",
    "relative_pose",
    "reproject_depth",
    "similarity_fit",
    "to_homogeneous",
    "unproject_depth",
    "validate_cam_from_world",
    "validate_finite",
    "validate_intrinsics",
    "validate_rotation",
]
