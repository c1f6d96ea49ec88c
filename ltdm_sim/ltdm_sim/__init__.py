"""MuJoCo simulation of the LTDM-Arm (no rclpy needed to import)."""

from ltdm_msgs_py.errors import LtdmError


class SimError(LtdmError):
    """Root of every error raised by ltdm_sim."""


__all__ = ["SimError"]
