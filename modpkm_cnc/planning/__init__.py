"""Planning stage: TOPP-RA under actuator limits (``joint_path``, ``topp``, ``window``, ``sampling``,
``checks``) and the end-to-end :func:`post` (G-code file -> MCAP joint stream)."""

from modpkm_cnc.planning.post import PostOptions, PostSummary, post

__all__ = ["PostOptions", "PostSummary", "post"]
