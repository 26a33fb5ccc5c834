"""Machine files other than the catalog's: the same guarantees for any composition a user writes
(non-orthogonal and offset rails, the other working mode, attachments off P, a tilted serial axis, a
rotation module without a serial axis, the Orthoglide carrying a universal joint)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modpkm_cnc.kinematics.machine import parse_machine

HEAD = """
[machine]
axes = {axes}
[translation]
kind = "{kind}"
{plane}
{rotation}
[tool]
length = {tool}
[conditioning]
psi = [0.01, 100.0]
kappa_max = 1e6
serial_margin_min = 0.0
parallel_margin_min = 0.0
[path]
path_tolerance = 0.01
orientation_tolerance = 0.05
"""


def actuator(name, kind, stroke, origin=None, direction=None, length=None, attachment=None, mode=1):
    lines = [f"[actuators.{name}]", f'kind = "{kind}"', f"direction = {list(map(float, direction))}",
             f"stroke = {list(map(float, stroke))}", "vmax = 1000.0", "amax = 10000.0"]
    if kind != "serial":
        lines += [f"origin = {list(map(float, origin))}", f"link_length = {float(length)}",
                  f"attachment = {list(map(float, attachment))}", f"mode = {mode}"]
    return "\n".join(lines) + "\n"


def workspace(ranges):
    body = "\n".join(f"{a} = {list(map(float, r))}" for a, r in ranges.items())
    return f"[workspace]\nhome = {[0.0] * len(ranges)}\n{body}\n"


def tilted_biglide_revolute():
    """Rails 60° apart with offsets, leg 2 in the other working mode, attachments off P, no serial axis:
    P stays in its plane, the tip height follows B."""
    e2 = (math.cos(math.radians(60)), math.sin(math.radians(60)), 0.0)
    text = HEAD.format(axes='["X", "Y", "B"]', kind="biglide", plane="plane_z = 200.0",
                       rotation='[rotation]\nkind = "revolute"\nlever_arm = 80.0', tool=120.0)
    text += actuator("q1", "ppa", (-2000, 2000), (-30, -300, 220), (1, 0, 0), 520, (10, 5, 20))
    text += actuator("q2", "ppa", (-2000, 2000), (300, -150, 195), e2, 480, (-8, 12, -5), mode=-1)
    text += actuator("q3", "puu", (-3000, 3000), (90, 20, 250), (0.0, 0.6, 0.8), 700, (80, 0, 30))
    return parse_machine(text + workspace({"X": (-40, 40), "Y": (-40, 40), "B": (-20, 20)}), "a", "a")


def orthoglide_universal():
    text = HEAD.format(axes='["X", "Y", "Z", "A", "B"]', kind="orthoglide", plane="",
                       rotation='[rotation]\nkind = "universal"\nlever_arm = 100.0', tool=150.0)
    for i in range(3):
        text += actuator(f"q{i + 1}", "ppa", (-1000, 1000), (0, 0, 150), np.eye(3)[i], 310, (0, 0, 0))
    text += actuator("q4", "puu", (-3000, 3000), (100, 0, 150), (0, 0, 1), 800, (100, 0, 0))
    text += actuator("q5", "puu", (-3000, 3000), (0, 100, 150), (0, 0, 1), 800, (0, 100, 0))
    ranges = {"X": (-30, 30), "Y": (-30, 30), "Z": (-30, 30), "A": (-15, 15), "B": (-15, 15)}
    return parse_machine(text + workspace(ranges), "b", "b")


def tilted_serial_universal():
    s = np.array([0.1, 0.0, 1.0]) / math.hypot(0.1, 1.0)
    text = HEAD.format(axes='["X", "Y", "Z", "A", "B"]', kind="biglide", plane="plane_z = 150.0",
                       rotation='[rotation]\nkind = "universal"\nlever_arm = 100.0', tool=150.0)
    text += actuator("q1", "ppa", (-2000, 2000), (0, 0, 150), (1, 0, 0), 450, (0, 0, 0))
    text += actuator("q2", "ppa", (-2000, 2000), (0, 0, 150), (0, 1, 0), 450, (0, 0, 0))
    text += actuator("z", "serial", (-500, 500), direction=s)
    text += actuator("q4", "puu", (-3000, 3000), (100, 0, 150), (0, 0, 1), 1200, (100, 0, 0))
    text += actuator("q5", "puu", (-3000, 3000), (0, 100, 150), (0, 0, 1), 1200, (0, 100, 0))
    ranges = {"X": (-80, 80), "Y": (-80, 80), "Z": (-100, 100), "A": (-20, 20), "B": (-20, 20)}
    return parse_machine(text + workspace(ranges), "c", "c")


BUILDERS = [tilted_biglide_revolute, orthoglide_universal, tilted_serial_universal]


@pytest.fixture(scope="module", params=BUILDERS, ids=lambda b: b.__name__)
def machine(request):
    return request.param()


def poses_of(m, n, seed):
    rng = np.random.default_rng(seed)
    return m.workspace_lo + (m.workspace_hi - m.workspace_lo) * rng.uniform(size=(n, len(m.axes)))


def test_round_trip(machine):
    x = poses_of(machine, 3000, 1)
    back = machine.forward(machine.inverse(x))
    err = np.abs(back - x)
    err[:, [a in "AB" for a in machine.axes]] *= math.pi / 180
    assert err.max() < 1e-9


def test_jacobians_against_finite_differences(machine):
    x = poses_of(machine, 30, 2)
    n, h = len(machine.axes), 1e-5
    dq = np.stack([(machine.inverse(x + h * np.eye(n)[i]) - machine.inverse(x - h * np.eye(n)[i])) / (2 * h)
                   for i in range(n)], -1)
    assert np.abs(machine.jacobian(x, at="tip") @ dq - np.eye(n)).max() < 1e-6
    a, b = machine.matrices(x)
    jp = machine.jacobian(x, at="pivot")
    jp[:, [a_ in "AB" for a_ in machine.axes]] *= math.pi / 180
    assert np.abs(a @ jp - b).max() < 1e-8 * np.abs(b).max()


def test_inverse_derivatives(machine):
    rng = np.random.default_rng(3)
    n = len(machine.axes)
    x0 = (machine.workspace_lo + machine.workspace_hi) / 2
    v = rng.uniform(-1, 1, n) * (machine.workspace_hi - machine.workspace_lo) * 0.3
    w = rng.uniform(-1, 1, n) * (machine.workspace_hi - machine.workspace_lo) * 0.3
    s = np.linspace(-1, 1, 21)
    path = lambda s: x0 + np.outer(s, v) + 0.5 * np.outer(s**2, w)  # noqa: E731
    d1, d2 = np.tile(v, (21, 1)) + np.outer(s, w), np.tile(w, (21, 1))
    q, dq, ddq = machine.inverse_derivatives(path(s), d1, d2)
    h = 1e-4
    qp, qm = machine.inverse(path(s + h)), machine.inverse(path(s - h))
    assert np.abs(dq - (qp - qm) / (2 * h)).max() < 1e-5
    assert np.abs(ddq - (qp - 2 * q + qm) / h**2).max() < 1e-3


def test_planar_module_keeps_p_in_its_plane():
    m = tilted_biglide_revolute()
    x = poses_of(m, 5, 4)
    # tip height follows B: t_z = plane_z - l·cos(B)
    tip_z = 200.0 - 120.0 * np.cos(np.radians(x[:, 2]))
    beta = np.radians(x[:, 2])
    p = np.stack([x[:, 0] + 120 * np.sin(beta), x[:, 1], tip_z + 120 * np.cos(beta)], -1)
    assert np.allclose(p[:, 2], 200.0)
    # leg 1 equation by hand: |P + d - (o + q e)| = L
    q = m.inverse(x)
    a1 = np.array([-30.0, -300.0, 220.0]) + q[:, :1] * [1.0, 0.0, 0.0]
    assert np.allclose(np.linalg.norm(p + [10.0, 5.0, 20.0] - a1, axis=1), 520.0)
