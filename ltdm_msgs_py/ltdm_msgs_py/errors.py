"""The root exception of ltdm_msgs_py and its specific kinds."""


class LtdmError(Exception):
    """Root of every error raised by ltdm_msgs_py."""


class WireError(LtdmError):
    """A datagram that is not a valid packet of the wire format."""


class ConversionError(LtdmError):
    """An array or message of the wrong size, shape, layout or type."""


class ParameterError(LtdmError):
    """A parameter value outside its declared type, range or choices."""
