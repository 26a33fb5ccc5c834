"""Many JSON messages of one shape filled with numbers in one compiled pass.

The viewing channels write a few messages per kept sample, all alike but for their numbers, and
formatting those numbers was most of their cost (about 150 ns a number by ``%``-formatting). A
:class:`Template` is the text of one row's messages with slots for its numbers; :meth:`Template.fill`
writes every row of a block into one buffer with a compiled loop (:mod:`modpkm_cnc.jit`).

Measured values are written in fixed point, to 1e-9 of their unit (nm for metres; the view is in SI
units), as the shortest decimal of ``round(v * 1e9) / 1e9``: ``0.5``, ``-0.000012346``, ``1.0``,
``0.0`` (no exponent, no trailing zeros, at least one digit after the point). Integers (times) are
written as integers.
"""

from __future__ import annotations

import re

import numpy as np

from modpkm_cnc.jit import compiled

# measured values are below this in magnitude, so that v * 1e9 is exact to well under 1e-9 of a unit
# (2**53 / 1e9 is about 9e6) and the fixed point fits an int64
LIMIT = 1e6
# slot kinds
_INT, _FIXED, _END = 0, 1, 2
_SLOT = re.compile(r"\{([if])(\d+)\}|\n")


class Template:
    """Messages of one row: literal text with slots ``{iK}`` (column K as an integer) and ``{fK}``
    (column K as a measured value, see the module docstring), messages separated by a newline (JSON
    text never holds a raw one). Other braces are literal text."""

    def __init__(self, text: str) -> None:
        literals, kinds, columns = [], [], []
        at = 0
        for m in _SLOT.finditer(text):
            literals.append(text[at:m.start()].encode())
            at = m.end()
            if m.group(0) == "\n":
                kinds.append(_END)
                columns.append(0)
            else:
                kinds.append(_INT if m.group(1) == "i" else _FIXED)
                columns.append(int(m.group(2)))
        literals.append(text[at:].encode())
        kinds.append(_END)  # the last message ends with the row
        columns.append(0)
        self.messages = kinds.count(_END)
        self._literals = np.frombuffer(b"".join(literals), dtype=np.uint8)
        self._ends = np.cumsum([len(x) for x in literals]).astype(np.int64)
        self._kinds = np.array(kinds, dtype=np.int64)
        self._cols = np.array(columns, dtype=np.int64)
        slots = self._kinds != _END
        self.columns = int(self._cols[slots].max()) + 1 if slots.any() else 0
        self._measured = np.unique(self._cols[self._kinds == _FIXED])
        self._integers = np.unique(self._cols[self._kinds == _INT])
        # a number takes at most 1 + 7 + 1 + 9 bytes (fixed, below LIMIT) or 1 + 16 (an integer below 2**53)
        self._row_bound = len(self._literals) + 21 * int(slots.sum())

    def fill(self, values: np.ndarray) -> list[bytes]:
        """The messages of every row of ``values`` (rows, columns) in row order (``messages`` per row).
        Integer columns must hold integers below 2**53, measured ones finite values below :data:`LIMIT`
        (a ValueError otherwise: JSON has no NaN, and nothing is written rounded away)."""
        values = np.ascontiguousarray(values, dtype=float)
        if values.ndim != 2 or values.shape[1] < self.columns:
            raise ValueError(f"values of shape {values.shape}: expected (rows, >= {self.columns})")
        if len(values) == 0:
            return []
        if not np.all(np.abs(values[:, self._measured]) < LIMIT):  # also false for NaN
            raise ValueError(f"a value to write is not finite or not below {LIMIT:g} in magnitude")
        ints = values[:, self._integers]
        if not np.all((np.abs(ints) < 2.0**53) & (ints == np.round(ints))):
            raise ValueError("an integer to write is not an integer below 2**53 in magnitude")
        out = np.empty(self._row_bound * len(values), dtype=np.uint8)
        bounds = np.empty(self.messages * len(values) + 1, dtype=np.int64)
        size = compiled(_fill)(self._literals, self._ends, self._kinds, self._cols, values, out, bounds)
        data = out[:size].tobytes()
        edges = bounds.tolist()
        return [data[a:b] for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _fill(literals, ends, kinds, cols, values, out, bounds):  # pragma: no cover (compiled)
    """Every row's messages into ``out``; ``bounds`` gets each message's start and the end of the last;
    returns the bytes written."""
    pos = 0
    message = 0
    bounds[0] = 0
    for r in range(values.shape[0]):
        start = 0
        for k in range(kinds.size):
            for b in range(start, ends[k]):
                out[pos] = literals[b]
                pos += 1
            start = ends[k]
            kind = kinds[k]
            if kind == 2:
                message += 1
                bounds[message] = pos
                continue
            v = values[r, cols[k]]
            n = np.int64(v) if kind == 0 else np.int64(np.rint(v * 1e9))
            if n < 0:
                out[pos] = 45  # -
                pos += 1
                n = -n
            whole = n if kind == 0 else n // 1_000_000_000
            width = 1
            rest = whole
            while rest >= 10:
                rest //= 10
                width += 1
            for i in range(width):
                out[pos + width - 1 - i] = 48 + whole % 10
                whole //= 10
            pos += width
            if kind == 0:
                continue
            out[pos] = 46  # .
            pos += 1
            frac = n % 1_000_000_000
            width = 9
            if frac == 0:
                width = 1
            while frac != 0 and frac % 10 == 0:
                frac //= 10
                width -= 1
            for i in range(width):
                out[pos + width - 1 - i] = 48 + frac % 10
                frac //= 10
            pos += width
    return pos
