"""Launch files, configs and the ``ltdm`` command of the LTDM-Arm suite."""

from ltdm_msgs_py.errors import LtdmError


class BringupError(LtdmError):
    """Root of every error raised by ltdm_bringup."""


__all__ = ["BringupError"]
