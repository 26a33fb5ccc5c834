"""Machine models of the modular PKM family: machine files, inverse/forward kinematics, Jacobians,
singularity margins and conditioning (psi, kappa). See ``docs/kinematics.md``.

Public API: :func:`load_machine`, :func:`list_machines`, :class:`Machine`, :class:`Conditioning`.
"""

from .analysis import Conditioning
from .machine import Machine, list_machines, load_machine, machines_dir

__all__ = ["Conditioning", "Machine", "list_machines", "load_machine", "machines_dir"]
