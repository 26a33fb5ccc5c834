"""Reading real values from a normalised RS-274/NGC line: numbers, parameters, expressions.

A normalised line is lower case without blanks (see :mod:`.lexer`); positions are indices into it.
Our own recursive reader, never ``eval``: ``[a op b ...]`` with LinuxCNC's five precedence levels
(``**`` > ``* / mod`` > ``+ -`` > ``eq ne gt ge lt le`` > ``and or xor``, all left-associative),
unary functions in degrees, and ``atan[y]/[x]``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Protocol

from modpkm_cnc.interpreter.parameters import MAX_PARAMETER, UndefinedParameter

TOLERANCE_EQUAL = 0.0001  # LinuxCNC compares EQ/NE with this tolerance

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)")
_NAME = re.compile(r"[a-z]+")


class ParseError(Exception):
    """A syntax or evaluation error at index ``pos`` of the normalised line."""

    def __init__(self, pos: int, message: str) -> None:
        super().__init__(message)
        self.pos, self.message = pos, message


class ParameterSource(Protocol):
    def get(self, index: int) -> float: ...
    def get_named(self, name: str) -> float: ...
    def exists_named(self, name: str) -> bool: ...


def _power(a: float, b: float, pos: int) -> float:
    if a < 0.0 and b != math.floor(b):
        raise ParseError(pos, "Attempt to raise negative to non-integer power")
    try:
        return float(a ** b)
    except (OverflowError, ZeroDivisionError) as exc:
        raise ParseError(pos, f"Cannot raise {a:g} to the power {b:g}") from exc


def _divide(a: float, b: float, pos: int) -> float:
    if b == 0.0:
        raise ParseError(pos, "Attempt to divide by zero")
    return a / b


def _modulo(a: float, b: float, pos: int) -> float:
    if b == 0.0:
        raise ParseError(pos, "Attempt to divide by zero")
    r = math.fmod(a, b)
    return r + abs(b) if r < 0.0 else r


def _b(x: bool) -> float:
    return 1.0 if x else 0.0


# operator name -> (precedence, function(a, b, pos))
_BINARY: dict[str, tuple[int, Callable[[float, float, int], float]]] = {
    "**": (6, _power),
    "*": (5, lambda a, b, p: a * b),
    "/": (5, _divide),
    "mod": (5, _modulo),
    "+": (4, lambda a, b, p: a + b),
    "-": (4, lambda a, b, p: a - b),
    "eq": (3, lambda a, b, p: _b(abs(a - b) < TOLERANCE_EQUAL)),
    "ne": (3, lambda a, b, p: _b(abs(a - b) >= TOLERANCE_EQUAL)),
    "gt": (3, lambda a, b, p: _b(a > b)),
    "ge": (3, lambda a, b, p: _b(a >= b)),
    "lt": (3, lambda a, b, p: _b(a < b)),
    "le": (3, lambda a, b, p: _b(a <= b)),
    "and": (2, lambda a, b, p: _b(a != 0.0 and b != 0.0)),
    "or": (2, lambda a, b, p: _b(a != 0.0 or b != 0.0)),
    "xor": (2, lambda a, b, p: _b((a != 0.0) != (b != 0.0))),
}
_WORD_OPERATORS = ("mod", "eq", "ne", "gt", "ge", "lt", "le", "and", "or", "xor")


def _acos(x: float, pos: int) -> float:
    if not -1.0 <= x <= 1.0:
        raise ParseError(pos, "Argument to acos out of range")
    return math.degrees(math.acos(x))


def _asin(x: float, pos: int) -> float:
    if not -1.0 <= x <= 1.0:
        raise ParseError(pos, "Argument to asin out of range")
    return math.degrees(math.asin(x))


def _sqrt(x: float, pos: int) -> float:
    if x < 0.0:
        raise ParseError(pos, "Negative argument to sqrt")
    return math.sqrt(x)


def _ln(x: float, pos: int) -> float:
    if x <= 0.0:
        raise ParseError(pos, "Zero or negative argument to ln")
    return math.log(x)


def _exp(x: float, pos: int) -> float:
    try:
        return math.exp(x)
    except OverflowError as exc:
        raise ParseError(pos, f"exp[{x:g}] overflows") from exc


def _round(x: float, pos: int) -> float:
    # LinuxCNC rounds half away from zero
    return float(math.floor(x + 0.5) if x >= 0.0 else -math.floor(-x + 0.5))


_UNARY: dict[str, Callable[[float, int], float]] = {
    "abs": lambda x, p: abs(x),
    "acos": _acos,
    "asin": _asin,
    "cos": lambda x, p: math.cos(math.radians(x)),
    "exp": _exp,
    "fix": lambda x, p: float(math.floor(x)),
    "fup": lambda x, p: float(math.ceil(x)),
    "round": _round,
    "ln": _ln,
    "sin": lambda x, p: math.sin(math.radians(x)),
    "sqrt": _sqrt,
    "tan": lambda x, p: math.tan(math.radians(x)),
}


_FUNCTION_NAMES = tuple(sorted((*_UNARY, "atan", "exists"), key=len, reverse=True))


def read_number(s: str, i: int) -> tuple[float, int]:
    """A plain signed decimal number (no exponent, as LinuxCNC)."""
    m = _NUMBER.match(s, i)
    if m is None:
        junk = re.match(r"[-+.]*", s[i:]).group()
        raise ParseError(i, f"bad number format (conversion failed) parsing '{junk}'")
    return float(m.group()), m.end()


def read_value(s: str, i: int, params: ParameterSource) -> tuple[float, int]:
    """A real value: number, ``#`` parameter, ``[expression]``, unary function, or signed value."""
    if i >= len(s):
        raise ParseError(i, "No characters found in reading real value (expected a number)")
    c = s[i]
    if c == "[":
        return read_expression(s, i, params)
    if c == "#":
        return read_parameter(s, i, params)
    if c in "+-":
        nxt = s[i + 1] if i + 1 < len(s) else ""
        if nxt and not nxt.isdigit() and nxt != ".":
            v, j = read_value(s, i + 1, params)
            return (-v if c == "-" else v), j
        return read_number(s, i)
    if c.isalpha():
        return read_unary(s, i, params)
    return read_number(s, i)


def read_parameter_index(s: str, i: int, params: ParameterSource) -> tuple[int | str, int]:
    """After a ``#`` at ``i``: the parameter number or the ``<name>``; returns (key, end)."""
    j = i + 1
    if j < len(s) and s[j] == "<":
        k = s.find(">", j + 1)
        if k < 0:
            raise ParseError(j, "Named parameter not terminated (expected '>')")
        name = s[j + 1:k]
        if not name:
            raise ParseError(j, "Empty named parameter name")
        return name, k + 1
    v, j2 = read_value(s, j, params)
    n = math.floor(v + 0.5)
    if abs(v - n) > 0.0001:
        raise ParseError(j, f"Non-integer value for parameter number: {v:g}")
    if not 1 <= n <= MAX_PARAMETER:
        raise ParseError(j, f"Parameter number out of range: #{n} (expected 1..{MAX_PARAMETER})")
    return int(n), j2


def read_parameter(s: str, i: int, params: ParameterSource) -> tuple[float, int]:
    key, j = read_parameter_index(s, i, params)
    if isinstance(key, str):
        try:
            return params.get_named(key), j
        except UndefinedParameter:
            raise ParseError(i, f"Named parameter #<{key}> not defined") from None
    return params.get(key), j


def read_unary(s: str, i: int, params: ParameterSource) -> tuple[float, int]:
    m = _NAME.match(s, i)
    name = m.group() if m else ""
    # names are matched greedily, but a following operator may be glued on: take the longest function
    for fn in _FUNCTION_NAMES:
        if name.startswith(fn):
            name = fn
            break
    else:
        raise ParseError(i, f"Unknown word starting with {s[i]} (expected a number, #parameter, "
                            "[expression] or function)")
    j = i + len(name)
    if j >= len(s) or s[j] != "[":
        raise ParseError(j, f"Left bracket missing after unary operation name {name.upper()}")
    if name == "exists":
        if j + 1 >= len(s) or s[j + 1] != "#":
            raise ParseError(j + 1, "Expected # reading parameter")
        if s.startswith("[#<", j):
            k = s.find(">", j)
            if k < 0:
                raise ParseError(j + 2, "Named parameter not terminated")
            found = params.exists_named(s[j + 3:k])
            k += 1
        else:
            v, k = read_value(s, j + 2, params)
            found = 1 <= v <= MAX_PARAMETER  # numbered parameters in range always exist
        if k >= len(s) or s[k] != "]":
            raise ParseError(k, "Expected ] reading bracketed parameter")
        return (1.0 if found else 0.0), k + 1
    v, j = read_expression(s, j, params)
    if name == "atan":
        if j >= len(s) or s[j] != "/":
            raise ParseError(j, "Slash missing after first ATAN argument")
        if j + 1 >= len(s) or s[j + 1] != "[":
            raise ParseError(j + 1, "Left bracket missing after slash with ATAN")
        x, j = read_expression(s, j + 1, params)
        return math.degrees(math.atan2(v, x)), j
    return _UNARY[name](v, i), j


def _read_operator(s: str, i: int) -> tuple[str, int]:
    if i >= len(s):
        raise ParseError(i, "Unclosed expression (expected ']')")
    c = s[i]
    if c == "*":
        return ("**", i + 2) if s.startswith("**", i) else ("*", i + 1)
    if c in "/+-]":
        return c, i + 1
    for op in _WORD_OPERATORS:
        if s.startswith(op, i):
            return op, i + len(op)
    raise ParseError(i, f"Unknown operation {s[i:i + 4]!r} (expected an operator or ']')")


def read_expression(s: str, i: int, params: ParameterSource) -> tuple[float, int]:
    """``[ ... ]`` starting at ``i`` (which holds ``[``); returns (value, index after ``]``)."""
    values: list[float] = []
    ops: list[tuple[str, int]] = []
    v, j = read_value(s, i + 1, params)
    values.append(v)
    while True:
        op_pos = j
        op, j = _read_operator(s, j)
        prec = 1 if op == "]" else _BINARY[op][0]
        while ops and _BINARY[ops[-1][0]][0] >= prec:
            name, p = ops.pop()
            b = values.pop()
            values[-1] = _BINARY[name][1](values[-1], b, p)
        if op == "]":
            return values[0], j
        ops.append((op, op_pos))
        v, j = read_value(s, j, params)
        values.append(v)
