"""One error hierarchy for labd.

Every error is a :class:`LabError` and also inherits the built-in that matches its phase, so callers
that only know Python's built-ins (``ValueError``, ``TimeoutError`` …) still catch the right thing.
"""

from __future__ import annotations


class LabError(Exception):
    """Root of every error labd raises on purpose."""


class ConfigError(LabError, ValueError):
    """A configuration, override or request value is wrong; nothing has moved."""


class BackendNotFoundError(ConfigError, LookupError):
    """No hardware backend is registered under the requested name."""


class TrajectoryError(ConfigError):
    """A desired trajectory is impossible for the rig (travel, velocity or acceleration limits)."""


class HardwareError(LabError, RuntimeError):
    """A backend failed while talking to the rig (or to the simulated rig)."""


class LifecycleError(HardwareError):
    """A backend was asked for something its lifecycle state does not allow (e.g. write while disarmed)."""


class LabTimeoutError(HardwareError, TimeoutError):
    """The rig did not answer in time (a missing sample, a DAQ that stopped sending)."""


class ProtocolError(HardwareError):
    """A frame from the DAQ is malformed: bad CRC, sequence gap, unknown id or length."""


class ControllerFault(LabError, ArithmeticError):
    """The control law hit a singularity, a non-finite value or a runaway; the command must be 0 V."""


class SafetyFault(LabError, RuntimeError):
    """A latched safety fault (travel limit, angle limit, e-stop, overruns …); only a reset clears it."""


class LogError(LabError, OSError):
    """An MCAP log cannot be written or read (unwritable path, full disk, truncated or foreign file)."""


class UnsafeFileError(LabError, OSError):
    """A file is refused: a link, FIFO, device or folder, outside its folder, or larger than allowed."""


class FitError(LabError, ValueError):
    """A system-identification fit cannot be made from the data it was given."""
