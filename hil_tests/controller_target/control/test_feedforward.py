"""Feed-forward: Coulomb compensation with its threshold, computed torque on the nominal model."""

import numpy as np
from numpy.testing import assert_allclose

from controller_target.control.feedforward import (COULOMB_FF_THRESHOLD_RAD_S,
                                                   coulomb_feedforward, rne_nominal)


def test_coulomb_compensation_sign_and_threshold():
    kf = np.array([2.0, 3.0, 4.0, 5.0, 6.0])
    v = np.array([0.5, -0.5, 0.0, 0.9e-3, -1.1e-3])
    assert COULOMB_FF_THRESHOLD_RAD_S == 1e-3
    assert_allclose(coulomb_feedforward(v, kf), [2.0, -3.0, 0.0, 0.0, -6.0])
    assert_allclose(coulomb_feedforward(v, kf, threshold_rad_s=0.0), [2.0, -3.0, 0.0, 5.0, -6.0])


def test_computed_torque_is_the_nominal_inverse_dynamics(puma):
    nominal = puma.nominal(mass_scale=1.15)
    q, qd, qdd = np.array([0.1, 0.5, -1.0, 0.2, 0.3, 0.4]), np.full(6, 0.3), np.full(6, -1.0)
    assert_allclose(rne_nominal(nominal, q, qd, qdd), nominal.rne(q, qd, qdd))
    assert_allclose(rne_nominal(nominal, q, qd, qdd, include_gravity=False),
                    nominal.rne(q, qd, qdd) - nominal.gravload(q), atol=1e-12)
    # at rest it is the holding torque
    assert_allclose(rne_nominal(nominal, q, np.zeros(6), np.zeros(6)), nominal.gravload(q),
                    atol=1e-12)
