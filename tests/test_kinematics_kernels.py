"""The compiled inverse kinematics with path derivatives (kinematics/kernels.py) against the model."""

from __future__ import annotations

import numpy as np
import pytest

from modpkm_cnc.errors import ReachError
from modpkm_cnc.kinematics import list_machines, load_machine, model
from modpkm_cnc.kinematics.kernels import inverse_jet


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
