"""Calibration core of the hybrid surgical robot: kinematics, pose from points, identification.

Pure numerics (numpy, scipy, OpenCV); no web framework, no global state. Frames and units follow
the contract: mm and rad, ``T_x_y`` maps y-coordinates to x, twists ``(v, w)``.
"""

from .errors import ConvergenceError, HybridCalError, IdentifiabilityError, InputError, ReachError
from .formats import default_robot, default_robot_description
from .robot import HybridRobot, pattern_grid

__all__ = [
    "ConvergenceError",
    "HybridCalError",
    "HybridRobot",
    "IdentifiabilityError",
    "InputError",
    "ReachError",
    "default_robot",
    "default_robot_description",
    "pattern_grid",
]
