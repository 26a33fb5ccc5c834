"""Imported by the planners' fork server: loads the compiled kernels once, so that every planner
process forked from it starts with them (see :func:`~modpkm_cnc.planning.parallel.local_executor`)."""

from modpkm_cnc.planning.kernels import warm

warm()
