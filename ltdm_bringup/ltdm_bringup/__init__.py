"""Launch files, configs and the ``ltdm`` command of the LTDM-Arm suite."""

from ltdm_msgs_py.errors import LtdmError


class BringupError(LtdmError):
    """Root of every error raised by ltdm_bringup."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C raises KeyboardInterrupt, so that a command ends as cleanly
    (a run's trial in progress recorded as cut short, its log finished), as ``ltdm up`` does."""


def raise_terminated(signum, frame) -> None:
    """A SIGTERM handler raising :class:`Terminated` (the CLI's, outside a run's loop)."""
    raise Terminated


def interrupt_status(exc: BaseException) -> int:
    """The exit status of a command ended by ``exc``: 143 for :class:`Terminated`, else 130
    (128 + the signal's number, as a shell reports it)."""
    return 143 if isinstance(exc, Terminated) else 130


__all__ = ["BringupError", "Terminated", "interrupt_status", "raise_terminated"]
