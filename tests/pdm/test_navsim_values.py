"""Regression against numbers produced by the unmodified upstream NAVSIM (main @ 0a380a9 and tag v1.1).

Facts from reference runs on the navsim-mini fixture (scene 3117be3416acbba3, the "accel2" candidate
x = v0 t + t^2 at 0.5 .. 4.0 s): NAVSIM's simulated states (LQR + bicycle). They pin the velocity-fit
quirk of NAVSIM's banded "difference" matrix (its -I block overwrites the +I block), which a textbook
first-difference jerk penalty misses by ~0.04 m/s^2 in the commanded acceleration.
"""
import numpy as np
import pytest

from pipelines.pdm.config import V1_CONFIG, V2_CONFIG
from pipelines.pdm.simulation import local_poses_to_samples, simulate

INITIAL = np.array([6.6461860258664051e+05, 3.9976509844555436e+06, 5.2359877559829870e-01, 10.0] + [0.0] * 7)
T0_US = 1631000001500000
POSES = np.stack([10.0 * np.arange(1, 9) * 0.5 + (np.arange(1, 9) * 0.5) ** 2, np.zeros(8), np.zeros(8)], -1)
# NAVSIM cand_sim_states at steps 1, 2, 5, 10, 20, 40: x, y, heading, vx, ax
STEPS = [1, 2, 5, 10, 20, 40]
EXPECTED = np.array([
    [6.6461946861204435e+05, 3.9976514844555436e+06, 5.2359877559829870e-01, 1.0067493675711377e+01, 6.7493675711376622e-01],
    [6.6462034048257186e+05, 3.9976519878302272e+06, 5.2359877559829870e-01, 1.0183447166393382e+01, 1.1595349068200453e+00],
    [6.6462302621450939e+05, 3.9976535384382848e+06, 5.2359877559804024e-01, 1.0677915855468614e+01, 1.8015002617787215e+00],
    [6.6462782739543996e+05, 3.9976563104013880e+06, 5.2359877559085399e-01, 1.1716023354767580e+01, 2.0931164856399134e+00],
    [6.6463880937695445e+05, 3.9976626508513712e+06, 5.2359877554147749e-01, 1.3837115052357372e+01, 2.0290048112894130e+00],
    [6.6466587275240454e+05, 3.9976782758984715e+06, 5.2359877564949331e-01, 1.7029534376363024e+01, 6.7120207393103370e-01],
])


@pytest.mark.parametrize("config", [V1_CONFIG, V2_CONFIG], ids=["v1", "v2"])
def test_simulation_matches_navsim_states(config):
    ref = local_poses_to_samples(INITIAL, T0_US, POSES[None], 0.5)
    states = simulate(INITIAL, ref, config)[0]
    got = states[STEPS][:, [0, 1, 2, 3, 5]]
    np.testing.assert_allclose(got, EXPECTED, rtol=0, atol=1e-8)
    assert np.all(states[1:, 4] == 0.0) and np.all(states[1:, 6] == 0.0)  # vy, ay
