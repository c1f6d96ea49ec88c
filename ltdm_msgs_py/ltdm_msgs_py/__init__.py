"""Shared interfaces of the LTDM-Arm suite (no rclpy needed to import)."""

from .errors import ConversionError, LtdmError, ParameterError, WireError

__all__ = ["ConversionError", "LtdmError", "ParameterError", "WireError"]
__version__ = "0.1.0"
