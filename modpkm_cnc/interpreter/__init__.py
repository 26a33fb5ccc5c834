"""RS-274/NGC (LinuxCNC dialect) interpreter: program text -> canonical moves."""

from modpkm_cnc.interpreter.interpreter import InterpreterOptions, interpret, read_tool_table
from modpkm_cnc.interpreter.moves import Move

__all__ = ["InterpreterOptions", "Move", "interpret", "read_tool_table"]
