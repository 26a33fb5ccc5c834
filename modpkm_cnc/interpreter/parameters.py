"""Numbered and named parameters of an RS-274/NGC program (LinuxCNC semantics).

Numbered parameters ``#1..#5602`` hold plain numbers; ``#1..#30`` are local to a subroutine call.
Named parameters ``#<name>`` are local to the call frame in which they are first set, unless the name
starts with ``_`` (global). Values are stored exactly as the program wrote them (program units);
the interpreter keeps its own copies of offsets in millimetres and refreshes the system parameters
(#5220 coordinate system, #5221.. offsets, #5400 tool, #5420.. position) when they change.
"""

from __future__ import annotations

MAX_PARAMETER = 5602
LOCAL_NUMBERED = 30  # #1..#30 are the call arguments, local to each frame


class UndefinedParameter(KeyError):
    """A named parameter was read before being set."""


class Parameters:
    """Parameter store with one frame of locals per subroutine call level."""

    __slots__ = ("numbered", "globals", "_locals", "_local_numbered", "readonly_hook", "system_hook")

    def __init__(self) -> None:
        self.numbered: dict[int, float] = {}
        self.globals: dict[str, float] = {}
        self._locals: list[dict[str, float]] = [{}]
        self._local_numbered: list[dict[int, float]] = [{}]
        # Called for names starting with "_" that are not set: returns a value or None
        self.readonly_hook = None
        # Called before reading #5400..#5429 (tool and position), which the interpreter keeps itself
        self.system_hook = None

    # -- numbered ------------------------------------------------------------------------------
    def get(self, index: int) -> float:
        if index <= LOCAL_NUMBERED:
            return self._local_numbered[-1].get(index, 0.0)
        if 5400 <= index < 5430 and self.system_hook is not None:
            self.system_hook()
        return self.numbered.get(index, 0.0)

    def set(self, index: int, value: float) -> None:
        if index <= LOCAL_NUMBERED:
            self._local_numbered[-1][index] = value
        else:
            self.numbered[index] = value

    # -- named ---------------------------------------------------------------------------------
    def get_named(self, name: str) -> float:
        if name.startswith("_"):
            value = self.globals.get(name)
            if value is None and self.readonly_hook is not None:
                value = self.readonly_hook(name)
        else:
            value = self._locals[-1].get(name)
        if value is None:
            raise UndefinedParameter(name)
        return value

    def exists_named(self, name: str) -> bool:
        try:
            self.get_named(name)
        except UndefinedParameter:
            return False
        return True

    def set_named(self, name: str, value: float) -> None:
        if name.startswith("_"):
            self.globals[name] = value
        else:
            self._locals[-1][name] = value

    # -- call frames ---------------------------------------------------------------------------
    @property
    def depth(self) -> int:
        return len(self._locals) - 1

    def push_frame(self, args: list[float]) -> None:
        self._locals.append({})
        self._local_numbered.append({i + 1: v for i, v in enumerate(args[:LOCAL_NUMBERED])})

    def pop_frame(self) -> None:
        if len(self._locals) > 1:
            self._locals.pop()
            self._local_numbered.pop()
