"""UDP bridge to the LTDM-Arm's EtherCAT hub (no rclpy needed to import)."""

from ltdm_msgs_py.errors import LtdmError


class DriverError(LtdmError):
    """Root of every error raised by ltdm_driver."""


__all__ = ["DriverError"]
