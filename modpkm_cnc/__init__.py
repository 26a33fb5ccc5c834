"""modpkm-cnc: G-code to actuator motion for the modular parallel machines of Chablat & Wenger.

The package mirrors the pipeline: ``interpreter`` (G-code -> canonical moves) -> ``path`` (exact,
blended tool path) -> ``kinematics`` (machine models) -> ``planning`` (TOPP-RA) -> ``output`` (MCAP,
exports, replay) -> ``service`` (REST jobs).
"""

__version__ = "0.1.0"
