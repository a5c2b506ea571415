"""Trajectory editing for TER-DAgger: nearest-point alignment, local segment optimisation, the
corrected trajectory and the residual training samples (paper, Sec. "Trajectory Editing Residual
DAgger"). Pure numpy/scipy; poses are ``(..., 7)`` ``[x, y, z, qw, qx, qy, qz]`` [m], unit
quaternions in MuJoCo's order. See docs/editing.md.
"""

from terdagger.editing.distance import nearest_point, pose_distance
from terdagger.editing.errors import EditingError
from terdagger.editing.residual import apply_residual, pose_residual
from terdagger.editing.samples import REGIONS, ResidualSamples, residual_samples
from terdagger.editing.segment import edit_segment, segment_objective
from terdagger.editing.trajectory import PAPER_WEIGHTS, CorrectedTrajectory, EditWeights, correct_trajectory

__all__ = [
    "PAPER_WEIGHTS",
    "REGIONS",
    "CorrectedTrajectory",
    "EditWeights",
    "EditingError",
    "ResidualSamples",
    "apply_residual",
    "correct_trajectory",
    "edit_segment",
    "nearest_point",
    "pose_distance",
    "pose_residual",
    "residual_samples",
    "segment_objective",
]
