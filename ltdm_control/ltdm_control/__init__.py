"""Muscle model, kinematics, controllers, recording and analysis (no rclpy needed to import)."""

from ltdm_msgs_py.errors import LtdmError


class ControlError(LtdmError):
    """Root of every error raised by ltdm_control."""


__all__ = ["ControlError"]
