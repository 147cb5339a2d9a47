"""Two-view and absolute-pose geometry on OpenCV and poselib."""

from verf.geometry.epipolar import (
    EssentialConfig, RelativePose, cheirality_mask, essential_from_pose, estimate_relative_pose,
    fundamental_from_essential, normalise, points_at_infinity, pose_from_essential, prefer_no_rotation,
    project_onto_epipolar_lines, pure_translation, relative_pose_given_rotation, relative_pose_with_inliers,
    sampson_distance, triangulate_depths,
)
from verf.geometry.pnp import AbsolutePose, PnPConfig, centre_covariance, solve_pnp, triangulate_rendered_pair

__all__ = [
    "EssentialConfig", "RelativePose", "cheirality_mask", "essential_from_pose", "estimate_relative_pose",
    "fundamental_from_essential", "normalise", "points_at_infinity", "pose_from_essential",
    "project_onto_epipolar_lines", "prefer_no_rotation", "pure_translation", "relative_pose_given_rotation", "relative_pose_with_inliers", "sampson_distance", "triangulate_depths", "AbsolutePose", "PnPConfig", "solve_pnp",
    "triangulate_rendered_pair", "centre_covariance",
]
