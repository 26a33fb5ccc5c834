"""Kinematics of the shipped machines: round trips, Jacobians against finite differences, exact path
derivatives, singular loci where the paper puts them, the Orthoglide check values, conditioning over the
declared workspaces and the typed errors just outside them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from modpkm_cnc.errors import ConditioningError, KinematicsError, ReachError, StrokeError
from modpkm_cnc.kinematics import analysis, load_machine
from modpkm_cnc.kinematics.machine import parse_machine
from modpkm_cnc.kinematics.rotation import one_leg_candidates

NAMES = ["biglide2", "biglide3", "orthoglide", "biglide4", "biglide5"]
MACHINES = {name: load_machine(name) for name in NAMES}


def random_poses(m, n, seed=0, shrink=1.0):
    rng = np.random.default_rng(seed)
    mid, half = (m.workspace_lo + m.workspace_hi) / 2, (m.workspace_hi - m.workspace_lo) / 2
    return mid + shrink * half * rng.uniform(-1, 1, (n, len(m.axes)))


def angle_mask(m):
    return np.array([a in "AB" for a in m.axes])


@pytest.mark.parametrize("name", NAMES)
def test_fk_ik_round_trip(name):
    m = MACHINES[name]
    poses = random_poses(m, 5000, seed=1)
    q = m.inverse(poses)
    back = m.forward(q)
    err = np.abs(back - poses)
    err[:, angle_mask(m)] *= math.pi / 180  # degrees -> rad
    assert err.max() < 1e-9
    assert np.abs(m.inverse(back) - q).max() < 1e-9


@pytest.mark.parametrize("name", NAMES)
def test_jacobian_tip_is_inverse_of_ik_differential(name):
    m = MACHINES[name]
    poses = random_poses(m, 50, seed=2)
    h = 1e-5
    n = len(m.axes)
    dq = np.stack([(m.inverse(poses + h * np.eye(n)[i]) - m.inverse(poses - h * np.eye(n)[i])) / (2 * h)
                   for i in range(n)], axis=-1)  # (N, nj, naxes): mm/mm and mm/deg
    jac = m.jacobian(poses, at="tip")
    assert np.abs(jac @ dq - np.eye(n)).max() < 1e-7


@pytest.mark.parametrize("name", NAMES)
def test_jacobian_pivot_against_fd_of_forward(name):
    """J at P maps joint rates to (Pdot, angle rates); P = tip + l·u built here from the FK output."""
    m = MACHINES[name]
    poses = random_poses(m, 30, seed=3)
    q = m.inverse(poses)

    def pivot_pose(qq):
        x = m.forward(qq, seed=poses)
        cols = {a: x[:, i] for i, a in enumerate(m.axes)}
        b = np.radians(cols.get("B", 0.0))
        g = np.radians(cols.get("A", 0.0))
        u = np.stack([np.sin(b) * np.cos(g), -np.sin(g) * np.ones_like(b), np.cos(b) * np.cos(g)], -1)
        p = np.stack([cols["X"], cols["Y"], cols.get("Z", np.zeros(len(x)))], -1) + m.tool_length * u
        return np.stack([p[:, "XYZ".index(a)] if a in "XYZ" else cols[a] for a in m.axes], -1)

    h = 1e-5
    nj = len(m.joint_names)
    fd = np.stack([(pivot_pose(q + h * np.eye(nj)[j]) - pivot_pose(q - h * np.eye(nj)[j])) / (2 * h)
                   for j in range(nj)], axis=-1)
    assert np.abs(m.jacobian(poses, at="pivot") - fd).max() < 1e-6


@pytest.mark.parametrize("name", NAMES)
def test_matrices_paper_form(name):
    m = MACHINES[name]
    poses = random_poses(m, 200, seed=4)
    a, b = m.matrices(poses)
    jac = m.jacobian(poses, at="pivot")
    jac[:, angle_mask(m)] *= math.pi / 180  # back to rad/mm
    assert np.abs(a @ jac - b).max() < 1e-8 * np.abs(b).max()
    # B diagonal; translation rows blind to the rotations (A block lower-triangular)
    assert np.count_nonzero(b - np.einsum("nii->ni", b)[:, :, None] * np.eye(b.shape[1])) == 0
    rot_cols = angle_mask(m)
    assert np.count_nonzero(a[:, _translation_rows(m)][:, :, rot_cols]) == 0


def _translation_rows(m):
    g = m.geometry
    rows = [int(j) for j, puu in zip(g.leg_joint, g.leg_puu, strict=True) if not puu]
    return rows + ([g.serial_joint] if g.serial_joint >= 0 else [])


@pytest.mark.parametrize("name", NAMES)
def test_inverse_derivatives_against_finite_differences(name):
    m = MACHINES[name]
    n = len(m.axes)
    rng = np.random.default_rng(5)
    x0 = random_poses(m, 1, seed=6, shrink=0.6)[0]
    amp, freq = rng.uniform(-1, 1, n) * (m.workspace_hi - m.workspace_lo) * 0.2, rng.uniform(0.5, 2, n)

    def path(s, order):
        s = np.asarray(s)[:, None]
        if order == 0:
            return x0 + amp * np.sin(freq * s)
        if order == 1:
            return amp * freq * np.cos(freq * s)
        return -amp * freq**2 * np.sin(freq * s)

    s = np.linspace(-1, 1, 41)
    q, dq, ddq = m.inverse_derivatives(path(s, 0), path(s, 1), path(s, 2))
    assert np.abs(q - m.inverse(path(s, 0))).max() == 0.0
    h = 1e-4
    qp, qm = m.inverse(path(s + h, 0)), m.inverse(path(s - h, 0))
    assert np.abs(dq - (qp - qm) / (2 * h)).max() < 1e-5
    assert np.abs(ddq - (qp - 2 * q + qm) / h**2).max() < 1e-3


def test_inverse_derivatives_match_jacobian():
    m = MACHINES["biglide5"]
    poses = random_poses(m, 20, seed=7)
    n = len(m.axes)
    inv_j = np.linalg.inv(m.jacobian(poses, at="tip"))
    for i in range(n):
        _, dq, ddq = m.inverse_derivatives(poses, np.tile(np.eye(n)[i], (20, 1)), np.zeros((20, n)))
        assert np.abs(dq - inv_j[:, :, i]).max() < 1e-9


# ---------------------------------------------------------------------------------------------------
# Singular loci


def test_biglide_parallel_singularity_legs_collinear():
    """Rails x and y through P_0, L = 450: links collinear (theta1 - theta2 = k·pi) at x = y = L/sqrt(2)."""
    m = MACHINES["biglide2"]
    a = 450 / math.sqrt(2)
    poses = np.array([[a, a], [a * 0.999, a * 0.999], [0.0, 0.0]])
    q = m.inverse(poses, check=False)
    x, y = poses.T
    link1 = np.stack([x - q[:, 0], y], -1)  # b1 - a1 with a1 = (q1, 0)
    link2 = np.stack([x, y - q[:, 1]], -1)
    cross = (link1[:, 0] * link2[:, 1] - link1[:, 1] * link2[:, 0]) / 450**2
    assert abs(cross[0]) < 1e-12 and abs(cross[1]) > 1e-4
    amat, _ = m.matrices(poses)
    assert abs(np.linalg.det(amat[0])) < 1e-9 * 450**2
    # at P = (0, L) both links lie exactly along y: A is exactly singular, J is an error, not inf/NaN
    with pytest.raises(ConditioningError, match="pose 1: parallel singularity") as info:
        m.jacobian(np.array([[0.0, 0.0], [0.0, 450.0]]))
    assert info.value.index == 1
    cond = m.conditioning(poses[1:])
    assert cond.parallel_margin[0] < 1e-2 and cond.psi[0, 0] > 20 * cond.psi[1, 0]
    assert cond.parallel_margin[1] == pytest.approx(1.0)


def test_biglide_serial_singularity_link_perpendicular_to_rail():
    m = MACHINES["biglide2"]
    poses = np.array([[0.0, 450.0 * (1 - 1e-10)], [0.0, 0.0]])
    cond = m.conditioning(poses)
    _, b = m.matrices(poses)
    assert cond.serial_margin[0] < 1e-4 and m.joint_names[cond.serial_leg[0]] == "q1"
    assert abs(b[0, 0, 0]) < 1e-4 * 450**2 and cond.psi[0, -1] < 1e-4
    assert cond.serial_margin[1] == pytest.approx(1.0)


def _bisect(f, lo, hi, iters=80):
    flo = f(lo)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if np.sign(f(mid)) == np.sign(flo):
            lo, flo = mid, f(mid)
        else:
            hi = mid
    return 0.5 * (lo + hi)


def test_puu_parallel_singularity_rod_in_line_with_lever():
    """biglide4 with l = 0 (tip = P): the rotation row of A vanishes where rod and lever are collinear,
    and there the two closed-form FK roots merge."""
    m = MACHINES["biglide4"].with_tool_length(0.0)
    pose = lambda beta: np.array([[30.0, 0.0, 0.0, beta]])  # noqa: E731
    arm = lambda beta: m.matrices(pose(beta))[0][0, 3, 3]  # noqa: E731
    assert np.sign(arm(0.0)) != np.sign(arm(150.0))
    beta = _bisect(arm, 0.0, 150.0)
    q = m.inverse(pose(beta), check=False)[0]
    b_rad = math.radians(beta)
    lever = 100.0 * np.array([math.cos(b_rad), 0.0, -math.sin(b_rad)])  # R_y(beta)·(h, 0, 0)
    rod = np.array([30.0, 0.0, 150.0]) + lever - np.array([100.0, 0.0, 150.0 + q[3]])
    assert np.linalg.norm(np.cross(lever, rod)) / (100.0 * 900.0) < 1e-9
    _, margin = one_leg_candidates((np.array([30.0, 0.0, 150.0]) - [100.0, 0.0, 150.0 + q[3]])[None],
                                   np.array([100.0, 0.0, 0.0]), 900.0)
    assert abs(margin[0]) < 1e-9
    assert m.conditioning(pose(beta)).parallel_margin[0] < 1e-9


def test_universal_parallel_singularity_gamma_rod():
    """biglide5: rotating gamma until the gamma lever R·(0, h, 0) lines up with its rod."""
    m = MACHINES["biglide5"].with_tool_length(0.0)
    pose = lambda g: np.array([[0.0, 0.0, 0.0, g, 0.0]])  # noqa: E731
    cond = lambda g: np.linalg.det(m.matrices(pose(g))[0][0, 3:, 3:])  # noqa: E731
    g = _bisect(cond, 0.0, -150.0)
    q = m.inverse(pose(g), check=False)[0]
    gr = math.radians(g)
    lever = 100.0 * np.array([0.0, math.cos(gr), math.sin(gr)])  # R_x(gamma)·(0, h, 0)
    rod = np.array([0.0, 0.0, 150.0]) + lever - np.array([0.0, 100.0, 150.0 + q[4]])
    assert np.linalg.norm(np.cross(lever, rod)) / (100.0 * 1200.0) < 1e-9


# ---------------------------------------------------------------------------------------------------
# Orthoglide check values (L = 1)

UNIT_ORTHOGLIDE = """
[machine]
axes = ["X", "Y", "Z"]
[translation]
kind = "orthoglide"
[tool]
length = 0.0
{acts}
[workspace]
home = [0.0, 0.0, 0.0]
X = [-0.01, 0.01]
Y = [-0.01, 0.01]
Z = [-0.01, 0.01]
[conditioning]
psi = [0.1, 10.0]
kappa_max = 100.0
[path]
path_tolerance = 0.01
orientation_tolerance = 0.05
"""


@pytest.fixture(scope="module")
def unit_orthoglide():
    acts = "".join(
        f"[actuators.q{i + 1}]\nkind = \"ppa\"\norigin = [0.0, 0.0, 0.0]\ndirection = {list(map(float, e))}\n"
        "link_length = 1.0\nattachment = [0.0, 0.0, 0.0]\nmode = 1\nstroke = [-5.0, 5.0]\nvmax = 1.0\n"
        "amax = 1.0\n" for i, e in enumerate(np.eye(3)))
    return parse_machine(UNIT_ORTHOGLIDE.format(acts=acts), "unit.toml", "unit")


def test_orthoglide_check_values(unit_orthoglide):
    m = unit_orthoglide
    poses = np.array([[0, 0, 0], np.ones(3) / math.sqrt(18), -np.ones(3) / math.sqrt(6)])
    assert np.abs(m.jacobian(poses[:1])[0] - np.eye(3)).max() < 1e-15
    psi = m.conditioning(poses).psi
    assert np.allclose(np.sort(psi[1]), [0.8, 0.8, 2.0], atol=1e-12)
    assert np.allclose(np.sort(psi[2]), [0.5, 2.0, 2.0], atol=1e-12)


def test_orthoglide_fk_matches_note_quadratic(unit_orthoglide):
    """Independent reference: p_i = (t + rho_i²)/(2 rho_i), a t² + t/2 + c = 0 (kinematics note)."""
    m = unit_orthoglide
    rng = np.random.default_rng(8)
    p = rng.uniform(-0.3, 0.3, (500, 3))
    rho = m.inverse(p)
    a = (1 / (4 * rho**2)).sum(1)
    c = (rho**2 / 4).sum(1) - 1.0
    roots = np.stack([(-0.5 + s * np.sqrt(0.25 - 4 * a * c)) / (2 * a) for s in (1, -1)], -1)
    t_true = (p**2).sum(1) - 1.0
    t = roots[np.arange(500), np.argmin(np.abs(roots - t_true[:, None]), 1)]
    ref = (t[:, None] + rho**2) / (2 * rho)
    assert np.abs(m.forward(rho) - ref).max() < 1e-12


def test_catalog_orthoglide_published_design():
    m = MACHINES["orthoglide"]
    assert np.all(m.workspace_hi - m.workspace_lo >= 199.5)
    assert m.stroke[0, 1] - m.stroke[0, 0] == pytest.approx(257.0)
    # the cube's corners are where the published bounds are met
    cond = m.conditioning(np.array([m.workspace_hi, m.workspace_lo]))
    assert cond.psi[0, 0] == pytest.approx(2.0, abs=0.01) and cond.psi[1, -1] == pytest.approx(0.5, abs=0.01)


@pytest.mark.parametrize("name", NAMES)
def test_isotropic_at_home(name):
    m = MACHINES[name]
    cond = m.conditioning(m.home[None])
    assert np.allclose(cond.psi, 1.0, atol=1e-12) and cond.kappa[0] == pytest.approx(1.0)


# ---------------------------------------------------------------------------------------------------
# Conditioning over the declared workspace, errors just outside


@pytest.mark.parametrize("name", NAMES)
def test_psi_within_bounds_over_declared_workspace(name):
    m = MACHINES[name]
    points = {2: 61, 3: 25, 4: 11, 5: 8}[len(m.axes)]
    poses = np.concatenate([analysis.grid(m.workspace_lo, m.workspace_hi, points),
                            random_poses(m, 20000, seed=9)])
    cond = m.conditioning(poses)
    lo, hi = m.psi_bounds
    assert cond.psi.min() >= lo and cond.psi.max() <= hi and cond.kappa.max() <= m.kappa_max
    assert cond.serial_margin.min() >= m.serial_margin_min
    assert cond.parallel_margin.min() >= m.parallel_margin_min
    m.check(poses)  # no error


def test_reach_error_names_pose_and_leg():
    m = MACHINES["biglide2"]
    poses = np.array([[0.0, 0.0], [10.0, 10.0], [0.0, 100.0], [0.0, 450.5]])
    with pytest.raises(ReachError) as info:
        m.inverse(poses, check=False)
    err = info.value
    assert err.index == 3 and err.what == "leg q1" and err.bound == 450.0
    assert err.value == pytest.approx(450.5) and "0.500 mm beyond" in str(err)


def test_nan_pose_is_a_reach_error():
    with pytest.raises(ReachError):
        MACHINES["biglide3"].inverse([[0.0, float("nan"), 0.0]])


def test_stroke_error_just_outside():
    m = MACHINES["orthoglide"]
    # rho1 = x + sqrt(L² - y² - z²) = x + 310 at y = z = 0 (P relative to the isotropic point)
    poses = np.array([[73.0, 0.0, 0.0], [73.6, 0.0, 0.0]])
    m.inverse(poses[:1])
    with pytest.raises(StrokeError) as info:
        m.inverse(poses)
    err = info.value
    assert (err.index, err.what, err.bound) == (1, "joint q1", 383.5)
    assert err.value == pytest.approx(383.6) and "by 0.1000 mm" in str(err)
    assert m.inverse(poses, check=False)[1, 0] == pytest.approx(383.6)


def test_conditioning_error_just_outside():
    m = MACHINES["biglide2"]
    with pytest.raises(ConditioningError) as info:
        m.check(np.array([[0.0, 0.0], [200.0, 200.0], [212.0, 212.0]]))
    assert info.value.index == 2 and info.value.what == "psi max" and info.value.value > 2.0


def test_check_reports_lowest_index_first():
    m = MACHINES["biglide3"]
    poses = np.array([[0.0, 0.0, 0.0], [215.0, 215.0, 0.0], [0.0, 0.0, 170.0]])
    with pytest.raises(ConditioningError):
        m.check(poses)
    with pytest.raises(StrokeError) as info:
        m.check(poses[[0, 2, 1]])
    assert info.value.index == 1 and info.value.what == "joint q3"


def test_forward_checks_strokes_and_assembly():
    m = MACHINES["biglide2"]
    with pytest.raises(StrokeError):
        m.forward([[700.0, 450.0]])
    with pytest.raises(ReachError, match="cannot be assembled"):
        m.forward([[700.0, 700.0]], check=False)  # circles of radius 450 about (700, 0) and (0, 700)


def test_forward_seed_selects_branch():
    m = MACHINES["biglide4"].with_tool_length(0.0)
    pose = np.array([[20.0, 10.0, 5.0, 10.0]])
    q = m.inverse(pose)
    assert np.allclose(m.forward(q), pose, atol=1e-9)
    # the other closed-form root of the revolute leg, taken when seeded close to it
    other = m.forward(q, seed=pose + [0, 0, 0, -100.0], check=False)
    assert abs(other[0, 3] - 10.0) > 1.0
    assert np.allclose(m.inverse(other, check=False), q, atol=1e-9)  # same joints, other assembly mode


def test_two_leg_newton_from_previous_sample():
    m = MACHINES["biglide5"]
    s = np.linspace(0, 1, 200)[:, None]
    poses = m.home + s * (m.workspace_hi - m.home) * 0.9
    q = m.inverse(poses)
    prev = np.vstack([m.home, poses[:-1]])
    assert np.abs(m.forward(q, seed=prev) - poses).max() < 1e-9


def test_tool_length_enters_tip_jacobian():
    m = MACHINES["biglide4"]
    pose = np.array([[0.0, 0.0, 0.0, 0.0]])
    jt, jp = m.jacobian(pose, at="tip")[0], m.jacobian(pose, at="pivot")[0]
    # rotating about y at P by dbeta moves the tip (l below P) by -l·dbeta along x
    assert jt[0] - jp[0] == pytest.approx(-150.0 * math.pi / 180 * jp[3], abs=1e-12)
    assert m.with_tool_length(0.0).jacobian(pose, at="tip")[0] == pytest.approx(jp)


@pytest.mark.parametrize("name", NAMES)
def test_batches_are_pose_by_pose(name):
    # Small batches take the same vectorised path as large ones: every row is the single-pose answer.
    m = MACHINES[name]
    poses = random_poses(m, 7, seed=11, shrink=0.8)
    rng = np.random.default_rng(12)
    d1, d2 = rng.normal(size=poses.shape), rng.normal(size=poses.shape)
    q, dq, ddq = m.inverse_derivatives(poses, d1, d2)
    seeds = np.roll(poses, 1, axis=0)
    batch = (q, dq, ddq, m.forward(q), m.forward(q, seed=seeds), m.jacobian(poses), m.conditioning(poses).psi)
    for i, pose in enumerate(poses):
        one = m.inverse_derivatives(pose, d1[i], d2[i])
        single = (*one, m.forward(one[0]), m.forward(one[0], seed=seeds[i]), m.jacobian(pose),
                  m.conditioning(pose).psi)
        for got, want in zip(single, batch, strict=True):
            np.testing.assert_array_equal(got[0], want[i])


@pytest.mark.parametrize("name", NAMES)
def test_empty_batch(name):
    m = MACHINES[name]
    none = np.zeros((0, len(m.axes)))
    assert m.inverse(none).shape == (0, len(m.joint_names))
    assert [a.shape for a in m.inverse_derivatives(none, none, none)] == [(0, len(m.joint_names))] * 3
    assert m.forward(np.zeros((0, len(m.joint_names)))).shape == (0, len(m.axes))
    assert m.jacobian(none).shape == (0, len(m.axes), len(m.joint_names))
    m.check(none)


@pytest.mark.parametrize("name", NAMES)
def test_with_tool_length_is_a_fresh_machine(name):
    # Per-geometry constants are derived once and kept: a machine made from a used one with another tool
    # length must agree with one made from an unused copy, and going back must give the original.
    m = load_machine(name)
    poses = random_poses(m, 9, seed=13, shrink=0.5)
    q = m.inverse(poses)
    jac = m.jacobian(poses)
    np.testing.assert_array_equal(m.forward(q), m.forward(q))  # fill whatever the first calls derive
    changed, fresh = m.with_tool_length(120.0), load_machine(name).with_tool_length(120.0)
    q_changed = changed.inverse(poses)
    np.testing.assert_array_equal(q_changed, fresh.inverse(poses))
    np.testing.assert_array_equal(changed.forward(q_changed), fresh.forward(q_changed))
    np.testing.assert_array_equal(changed.jacobian(poses), fresh.jacobian(poses))
    assert np.abs(changed.forward(q_changed, check=False) - poses).max() < 1e-9
    back = changed.with_tool_length(m.tool_length)
    np.testing.assert_array_equal(back.inverse(poses), q)
    np.testing.assert_array_equal(back.forward(q), m.forward(q))
    np.testing.assert_array_equal(back.jacobian(poses), jac)


def test_wrong_shape_is_rejected():
    with pytest.raises(ValueError, match="shape"):
        MACHINES["biglide2"].inverse(np.zeros((3, 3)))


def test_kinematics_errors_are_modpkm_errors():
    assert issubclass(ReachError, KinematicsError)


# ---------------------------------------------------------------------------------------------------
# Property tests (hypothesis): any pose of the declared box


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(NAMES), frac=st.lists(st.floats(0.0, 1.0), min_size=5, max_size=5))
def test_property_round_trip_and_jacobian(name, frac):
    m = MACHINES[name]
    pose = m.workspace_lo + (m.workspace_hi - m.workspace_lo) * np.array(frac[: len(m.axes)])
    q = m.inverse(pose)
    back = m.forward(q)
    scale = np.where(angle_mask(m), math.pi / 180, 1.0)
    assert np.abs((back - pose) * scale).max() < 1e-9
    n = len(m.axes)
    _, dq, _ = m.inverse_derivatives(np.tile(pose, (n, 1)), np.eye(n), np.zeros((n, n)))
    assert np.abs(m.jacobian(pose)[0] @ dq.T - np.eye(n)).max() < 1e-9
