"""Tool path stage: canonical moves -> runs of exact, blended pieces separated by stops.

``build_path(moves, axes=..., options=PathOptions(...))`` yields :class:`Stop` and :class:`Run`
alternately; see ``docs/path.md``.
"""

from modpkm_cnc.path.build import PathOptions, build_path, merge_naive_cam
from modpkm_cnc.path.run import Run, Stop

__all__ = ["PathOptions", "Run", "Stop", "build_path", "merge_naive_cam"]
