"""The viewing channels' messages as the tests' references write them: ``json.dumps`` of the documented
dict, with the measured numbers (wrapped in :class:`Measured`) in 9 significant digits, as
``modpkm_cnc.output.viewing.NUMBER`` says."""

from __future__ import annotations

import json
import re

_MARK = "\u0001"  # never in a message of the tests


class Measured(float):
    """A measured value (position, velocity, quaternion component ...): written as ``%.9g``."""


def dumps(msg) -> str:
    def marked(o):
        if isinstance(o, Measured):
            return f"{_MARK}{o:.9g}{_MARK}"
        if isinstance(o, dict):
            return {k: marked(v) for k, v in o.items()}
        if isinstance(o, list):
            return [marked(v) for v in o]
        return o

    return re.sub(r'"\\u0001(.*?)\\u0001"', r"\1", json.dumps(marked(msg)))
