import numpy as np
import pytest
from scipy.integrate import solve_ivp

from vlmmpc.control.plant import Plant, discretize


def test_zoh_matches_numerical_integration():
    tau, dt, u = 0.5, 0.1, 1.7
    a_d, b_d = discretize(tau, dt)
    x0 = np.array([3.0, 8.0, -0.4])
    sol = solve_ivp(lambda t, x: [x[1], x[2], (u - x[2]) / tau], (0, dt), x0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a_d @ x0 + b_d * u, sol.y[:, -1], atol=1e-9)


def test_acceleration_follows_the_command_with_the_lag():
    p = Plant(tau=0.5, dt=0.1, x=np.array([0.0, 10.0, 0.0]))
    for _ in range(5):  # 0.5 s = one time constant
        p.step(1.0)
    assert p.x[2] == pytest.approx(1 - np.exp(-1), abs=1e-9)


def test_never_reverses():
    p = Plant(x=np.array([0.0, 0.3, -3.0]))
    for _ in range(30):
        p.step(-3.5)
        assert p.x[1] >= 0.0
    s_stop = p.x[0]
    for _ in range(10):
        p.step(-3.5)
    assert p.x[0] == pytest.approx(s_stop) and p.x[1] == 0.0


def test_bad_discretisation_arguments():
    with pytest.raises(ValueError):
        discretize(0.0, 0.1)
