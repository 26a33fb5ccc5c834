"""The viewing channels' messages as the tests' references write them: ``json.dumps`` of the documented
dict, with the measured numbers (wrapped in :class:`Measured`) in fixed point to 1e-9, as
:mod:`modpkm_cnc.output.text` says."""

from __future__ import annotations

import json
import re

_MARK = "\u0001"  # never in a message of the tests


class Measured(float):
    """A measured value (position, velocity, quaternion component ...): written in fixed point."""


def fixed(v: float) -> str:
    """The shortest decimal of round(v * 1e9) / 1e9 with at least one digit after the point."""
    n = round(v * 1e9)
    digits = f"{abs(n):010d}"  # at least one before the point
    whole, frac = digits[:-9], digits[-9:].rstrip("0") or "0"
    return f"{'-' if n < 0 else ''}{whole}.{frac}"


def dumps(msg) -> str:
    def marked(o):
        if isinstance(o, Measured):
            return f"{_MARK}{fixed(o)}{_MARK}"
        if isinstance(o, dict):
            return {k: marked(v) for k, v in o.items()}
        if isinstance(o, list):
            return [marked(v) for v in o]
        return o

    return re.sub(r'"\\u0001(.*?)\\u0001"', r"\1", json.dumps(marked(msg)))
