"""The classical keypose baseline: above the keypose first, then onto it, asking for the event."""

from types import SimpleNamespace

import numpy as np
import torch

from egoshot import geometry as geo
from egoshot.data.proliferate import state_vector
from egoshot.policies.keypose import APPROACH, SPEED, KeyposePolicy


def _policy():
    down = np.diag([1.0, -1.0, -1.0])
    keys = [geo.make_T(down, [0.0, 0.0, 0.02]), geo.make_T(down, [0.1, 0.0, 0.1])]
    bundle = SimpleNamespace(keyposes=keys, coarse_dt=0.5, policy=SimpleNamespace(config=SimpleNamespace(n_points=8)))
    return KeyposePolicy(bundle), keys


def _path(policy, T, closed, progress):
    s = torch.from_numpy(state_vector(T, closed, progress)).float()[None, None].repeat(1, 2, 1)
    a = policy.predict_action(None, s)[0].numpy()
    p = T[:3, 3] + np.cumsum(a[:, :3] * policy.dt, axis=0)
    return a, p


def test_comes_down_onto_the_keypose_from_above():
    policy, keys = _policy()
    start = geo.make_T(np.diag([1.0, -1.0, -1.0]), [-0.3, 0.1, 0.05])  # low and to the side
    a, p = _path(policy, start, False, 0.0)
    assert np.all(a[:, 6] == 1.0)  # asks to close
    assert np.linalg.norm(a[:, :3], axis=1).max() <= SPEED + 1e-6
    lateral = np.linalg.norm(p[:, :2] - keys[0][:2, 3], axis=1)
    low = p[:, 2] < keys[0][2, 3] + 0.5 * APPROACH
    assert not np.any(low & (lateral > 0.02))  # never low while still beside it
    assert np.linalg.norm(p[-1] - keys[0][:3, 3]) < 0.01  # and ends on it


def test_after_the_last_event_it_rises_and_stays():
    policy, keys = _policy()
    a, p = _path(policy, keys[1], False, 1.0)
    assert np.all(a[:, 6] == 0.0)  # no more events: keeps its (open) command
    assert np.allclose(p[-1], keys[1][:3, 3] + [0, 0, APPROACH], atol=0.005)
