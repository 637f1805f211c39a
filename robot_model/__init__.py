"""Robot descriptions and rigid-body math on Pinocchio.

The PUMA560 is built in (standard DH, Corke & Armstrong-Helouvry 1994 dataset); any URDF
arm loads through Pinocchio. See docs/robot_model.md for sources, conventions and figures.

    from robot_model import RobotModel, DriveParams, IKResult
    from robot_model.trajectory import jtraj, ctraj, ctraj_to_joints, Trajectory
"""

from robot_model.drive import DriveParams
from robot_model.errors import RobotModelError, URDFError
from robot_model.ik import IKResult
from robot_model.model import RobotModel

__all__ = ["RobotModel", "DriveParams", "IKResult", "RobotModelError", "URDFError"]
