"""The compiled kinematics (kinematics/kernels.py) against the model: the inverse with path derivatives,
the conditioning at P."""

from __future__ import annotations

import numpy as np
import pytest

from modpkm_cnc.errors import ReachError
from modpkm_cnc.kinematics import analysis, list_machines, load_machine, model
from modpkm_cnc.kinematics.kernels import inverse_jet, pivot_indices


@pytest.mark.parametrize("name", list_machines())
def test_compiled_inverse_is_the_model_bit_for_bit(name):
    m = load_machine(name)
    rng = np.random.default_rng(11)
    lo, hi = np.asarray(m.workspace_lo, float), np.asarray(m.workspace_hi, float)
    x = rng.uniform(lo, hi, (3000, lo.size))
    d1, d2 = rng.normal(size=x.shape), 10 * rng.normal(size=x.shape)
    ref, _ = model.inverse(m.geometry, x, d1, d2)
    q, dq, ddq, disc = inverse_jet(m.geometry, x, d1, d2)
    for ours, theirs in ((q, ref.value), (dq, ref.d1), (ddq, ref.d2)):
        assert np.array_equal(ours, theirs)
    assert (disc > 0).all()
    assert all(np.array_equal(a, b) for a, b in zip(m.inverse_derivatives(x, d1, d2), (q, dq, ddq),
                                                        strict=True))


def test_out_of_reach_is_the_model_error():
    m = load_machine("biglide3")
    x = np.array([[0.0, 0.0, 0.0], [5000.0, 0.0, 0.0]])
    _, _, _, disc = inverse_jet(m.geometry, x, np.zeros_like(x), np.zeros_like(x))
    assert (disc[1] < 0).any()
    with pytest.raises(ReachError) as err:
        m.inverse_derivatives(x, np.zeros_like(x), np.zeros_like(x))
    assert err.value.index == 1 and "out of reach" in str(err.value)



# ---------------------------------------------------------------------------------------------------
# Conditioning: compiled singular values (analysis.pivot_conditioning) against LAPACK's


def _same_conditioning(ours, ref, rtol):
    np.testing.assert_allclose(ours.psi, ref.psi, rtol=rtol, atol=0)  # inf == inf, 0 == 0
    np.testing.assert_allclose(ours.kappa, ref.kappa, rtol=rtol, atol=0)
    np.testing.assert_allclose(ours.parallel_margin, ref.parallel_margin, rtol=rtol, atol=1e-15)
    assert np.array_equal(ours.serial_margin, ref.serial_margin)
    assert np.array_equal(ours.serial_leg, ref.serial_leg)


def _both(m, x):
    q, piv = model.inverse(m.geometry, x)
    return (analysis.pivot_conditioning(m.geometry, piv, q.value),
            analysis.conditioning(m.geometry, piv, q.value))


@pytest.mark.parametrize("name", list_machines())
def test_compiled_conditioning_is_lapacks(name):
    m = load_machine(name)
    rng = np.random.default_rng(5)
    lo, hi = np.asarray(m.workspace_lo, float), np.asarray(m.workspace_hi, float)
    x = rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo), (4000, lo.size))  # also past the bounds
    x = x[np.all(inverse_jet(m.geometry, x, 0 * x, 0 * x)[3] >= 0, axis=1)]  # the reachable ones
    ours, ref = _both(m, x)
    assert x.shape[0] > 1000 and ref.kappa.max() > 2.0  # well past the usable conditioning too
    _same_conditioning(ours, ref, 1e-12)
    inside = x[(ref.kappa <= m.kappa_max) & (ref.psi[:, 0] <= m.psi_bounds[1])
               & (ref.psi[:, -1] >= m.psi_bounds[0]) & (ref.serial_margin >= m.serial_margin_min)
               & (ref.parallel_margin >= m.parallel_margin_min)
               & np.all((m.inverse(x, check=False) >= m.stroke[:, 0]) & (m.inverse(x, check=False)
                                                                          <= m.stroke[:, 1]), axis=1)]
    assert inside.shape[0] > 100
    np.testing.assert_allclose(m.check(inside).psi, _both(m, inside)[1].psi, rtol=1e-12)


def test_compiled_conditioning_at_the_singular_loci():
    """biglide2: at (0, L) both links lie along y, so A is singular and link 1 is perpendicular to its
    rail; at (100, L) only link 1 is (B has an exact 0 in both: the compiled path hands those poses to
    LAPACK, and at (100, L) its psi are what comes back); near (a, a), a = L/sqrt(2), the links are
    almost collinear (kappa ~ 1e3)."""
    m = load_machine("biglide2")
    a = 450 / np.sqrt(2)
    x = np.array([[0.0, 450.0], [a, a], [a * 0.999, a * 0.999], [0.0, 450.0 * (1 - 1e-10)], [0.0, 0.0],
                  [100.0, 450.0], [-120.0, -450.0]])
    ours, ref = _both(m, x)
    assert ref.psi[0, 0] == np.inf and ref.psi[0, -1] == 0.0  # what a singular pose reports
    assert ref.kappa[2] > 100 and ref.psi[3, -1] < 1e-4
    assert np.isfinite(ref.psi[5, 0]) and ref.psi[5, 0] > 1 and ref.psi[5, -1] == 0.0  # serial only
    _same_conditioning(ours, ref, 1e-9)


def _sweeps(m, x):
    q, piv = model.inverse(m.geometry, x)
    a_mat, b_mat = model.matrices(m.geometry, piv, q.value)
    return pivot_indices(a_mat, np.diagonal(b_mat, axis1=1, axis2=2), m.geometry.layout.row_scale,
                         m.geometry.layout.axis_scale)[3]


@pytest.mark.parametrize("name", list_machines())
def test_compiled_conditioning_converges_in_a_few_sweeps(name):
    """Jacobi stops once every column pair is orthogonal to rounding: with a test tighter than that,
    about 8 % of the poses ran all 60 sweeps (20× the cost; on biglide3 and 5, a whole plunge along Z)."""
    m = load_machine(name)
    lo, hi = np.asarray(m.workspace_lo, float), np.asarray(m.workspace_hi, float)
    x = np.random.default_rng(8).uniform(lo, hi, (20000, lo.size))
    assert _sweeps(m, x).max() <= 8


def test_compiled_conditioning_converges_on_the_plunges_that_did_not():
    plunges = {"biglide3": [120.76048279, -130.18887354, np.nan],
               "biglide5": [33.45095153, -70.35082029, np.nan, -1.81153732, -19.24533191],
               "biglide2": [46.0, -47.0]}
    for name, pose in plunges.items():
        m = load_machine(name)
        x = np.tile(pose, (50, 1))
        if "Z" in m.axes:
            k = m.axes.index("Z")
            x[:, k] = np.linspace(m.workspace_lo[k], m.workspace_hi[k], 50)
        assert _sweeps(m, x).max() <= 8, name
        ours, ref = _both(m, x)
        _same_conditioning(ours, ref, 1e-12)


def test_compiled_singular_values_of_random_matrices():
    """The kernel alone: psi = 1/sigma(M) with M = B⁻¹·A·S⁻¹ and |det A|/prod(row scale), against LAPACK
    on well- and ill-conditioned matrices (kappa up to 1e10) of every size a machine can have."""
    rng = np.random.default_rng(3)
    for dim in range(2, 7):
        u, _ = np.linalg.qr(rng.normal(size=(300, dim, dim)))
        v, _ = np.linalg.qr(rng.normal(size=(300, dim, dim)))
        wide = rng.random((300, 1)) < 0.5
        sigma = np.where(wide, 10.0 ** rng.uniform(-10, 0, (300, dim)), rng.uniform(0.5, 2.0, (300, dim)))
        a = u @ (sigma[..., None] * v)
        bd = rng.uniform(0.5, 3.0, (300, dim)) * rng.choice([-1, 1], (300, dim))
        rows, cols = rng.uniform(0.5, 2, dim), rng.uniform(0.5, 2, dim)
        psi, parallel, serial, sweeps = pivot_indices(a, bd, rows, cols)
        mats = a / bd[..., None] / cols
        sv = np.linalg.svd(mats, compute_uv=False)
        assert not serial.any()
        assert np.all(np.abs(1.0 / psi[:, ::-1] - sv) <= 1e-13 * sv[:, :1])
        det = np.abs(np.linalg.det(a)) / np.prod(rows)  # both to about eps·kappa, relative
        assert np.all(np.abs(parallel - det) <= 1e-14 * (sv[:, 0] / sv[:, -1]) * det)
        assert np.all(np.diff(psi, axis=1) <= 0) and sweeps.max() <= 12
    bd[0, 1] = 0.0
    assert pivot_indices(a, bd, rows, cols)[2].tolist() == [True] + [False] * 299
