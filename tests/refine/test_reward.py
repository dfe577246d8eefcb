"""The fine reward on hand-made cases, and the 5 cm sphere."""

import numpy as np
import pytest

from egoshot.refine.reward import SPHERE, RewardConfig, direction_angle, fine_reward, into_sphere

C = RewardConfig(alpha=2.0, k=0.3, beta=0.5, delta=0.7, theta_max=np.radians(30), d_c=0.01)
TARGET = np.array([0.5, 0.0, 0.2])


def test_aligned_short_step_earns_k_and_beta():
    p = TARGET + [0.1, 0.0, 0.0]
    r = fine_reward(p, TARGET, step=np.array([-0.005, 0.0, 0.0]), coarse=np.array([-1.0, 0.1, 0.0]), config=C)
    assert r == pytest.approx(-2.0 * 0.1 + 0.3 + 0.5)


def test_aligned_long_step_earns_k_only():
    p = TARGET + [0.0, 0.0, 0.3]
    r = fine_reward(p, TARGET, step=np.array([0.0, 0.0, -0.02]), coarse=np.array([0.0, 0.0, -0.1]), config=C)
    assert r == pytest.approx(-2.0 * 0.3 + 0.3)


def test_step_against_the_coarse_direction_is_fined():
    p = TARGET + [0.0, 0.2, 0.0]
    r = fine_reward(p, TARGET, step=np.array([0.0, 0.004, 0.0]), coarse=np.array([0.0, -1.0, 0.0]), config=C)
    assert r == pytest.approx(-2.0 * 0.2 - 0.7)
    # Just past theta_max is misaligned, just inside is aligned.
    off = lambda deg: np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg)), 0.0]) * 0.005  # noqa: E731
    assert fine_reward(TARGET, TARGET, off(31), np.array([1.0, 0, 0]), C) == pytest.approx(-0.7)
    assert fine_reward(TARGET, TARGET, off(29), np.array([1.0, 0, 0]), C) == pytest.approx(0.8)


def test_holding_still_has_no_direction():
    assert direction_angle(np.zeros(3), np.array([1.0, 0, 0])) == 0.0
    assert fine_reward(TARGET, TARGET, np.zeros(3), np.zeros(3), C) == pytest.approx(0.8)


@pytest.mark.parametrize("seed", range(5))
def test_fine_action_never_leaves_the_sphere(seed):
    rng = np.random.default_rng(seed)
    for a in rng.uniform(-3, 3, (200, 3)):
        assert np.linalg.norm(into_sphere(a)) <= SPHERE + 1e-12
    assert np.allclose(into_sphere([0.2, -0.4, 0.1]), SPHERE * np.array([0.2, -0.4, 0.1]))  # inside: linear
    assert np.linalg.norm(into_sphere([1.0, 1.0, 1.0])) == pytest.approx(SPHERE)
