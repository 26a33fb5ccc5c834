"""Error types of modpkm-cnc.

Every error a user can provoke is a :class:`ModpkmError`; the CLI prints ``str(error)`` and exits with
status 2, never a traceback. Subclasses carry the location (file, line, column, key, leg) as attributes
so that the service can return them as structured data.
"""

from __future__ import annotations


class ModpkmError(Exception):
    """Base class of every error the product reports to a user."""

    def __reduce__(self):
        # Errors cross process boundaries (parallel planning, Celery): rebuild from the message and the
        # attributes, since the subclasses' __init__ signatures differ from Exception's.
        return _restore, (type(self), str(self), self.__dict__)


def _restore(cls: type[ModpkmError], message: str, state: dict) -> ModpkmError:
    error = cls.__new__(cls)
    Exception.__init__(error, message)
    error.__dict__.update(state)
    return error


class GCodeError(ModpkmError):
    """A G-code program was rejected: ``file:line:col: message`` (line and column 1-based)."""

    def __init__(self, file: str, line: int, col: int, message: str) -> None:
        self.file, self.line, self.col, self.message = file, line, col, message
        super().__init__(f"{file}:{line}:{col}: {message}")


class MachineFileError(ModpkmError):
    """A machine file was rejected: ``file: key: message``."""

    def __init__(self, file: str, key: str, message: str) -> None:
        self.file, self.key, self.message = file, key, message
        super().__init__(f"{file}: {key}: {message}" if key else f"{file}: {message}")


class KinematicsError(ModpkmError):
    """A pose the machine cannot take (out of reach, off a stroke, outside the conditioning bounds).

    ``index`` is the first offending pose of the batch, ``what`` names the leg, joint or index
    (e.g. ``"leg q2"`` or ``"psi"``), ``value`` and ``bound`` are in the units given by ``unit``.
    """

    def __init__(
        self, message: str, *, index: int = 0, what: str = "", value: float = float("nan"),
        bound: float = float("nan"), unit: str = "",
    ) -> None:
        self.index, self.what, self.value, self.bound, self.unit = index, what, value, bound, unit
        super().__init__(message)


class ReachError(KinematicsError):
    """The pose is outside the reach of a leg (the leg equation has no real root)."""


class StrokeError(KinematicsError):
    """An actuator would leave its stroke."""


class ConditioningError(KinematicsError):
    """psi, kappa or a singularity margin is outside the machine's bounds."""


class PlanningError(ModpkmError):
    """A move cannot be planned safely; names the G-code file and line when known."""

    def __init__(self, message: str, *, file: str = "", line: int = 0) -> None:
        self.file, self.line = file, line
        where = f"{file}:{line}: " if file and line else ""
        super().__init__(f"{where}{message}")


class Cancelled(ModpkmError):
    """The job was cancelled by its caller before it finished; nothing was written."""
