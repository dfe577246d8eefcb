"""Trajectory runs, zero-lag smoothing, outlier removal, pose smoothing and directional actions."""

import numpy as np
from scipy.spatial.transform import Rotation

from egoshot.motion.trajectory import (directional_actions, hampel, runs, smooth, smooth_poses, smooth_series,
                                       window_velocities)


def test_runs_split_at_gaps_and_breaks():
    """A gap in the frames and a break frame each start a new run; a break on a gap adds nothing."""
    frames = np.array([0, 1, 2, 3, 5, 6, 7, 10, 11])
    spans = [(r.start, r.stop) for r in runs(frames, breaks=[2, 8])]
    assert spans == [(0, 2), (2, 4), (4, 7), (7, 9)]
    assert [(r.start, r.stop) for r in runs(np.arange(5))] == [(0, 5)]


def test_smooth_has_no_lag_and_removes_noise():
    """Savitzky-Golay on a noisy ramp: mean residual to the true ramp ~0 (no lag) and less noise."""
    rng = np.random.default_rng(0)
    t = np.arange(201)
    truth = np.stack([0.01 * t, -0.02 * t], axis=1)  # 0.01 per sample: a 1-sample lag would be a 0.01 bias
    noisy = truth + rng.normal(0, 0.002, truth.shape)
    res = smooth(noisy, 15) - truth
    assert np.all(np.abs(res.mean(axis=0)) < 0.0005)
    assert np.all(res.std(axis=0) < 0.5 * (noisy - truth).std(axis=0))
    assert np.array_equal(smooth(noisy[:4], 15), noisy[:4])  # too short: left as is


def test_smoothing_spans_missed_frames_on_their_times():
    """Samples of a curve with frames missed here and there (as where the hand or the camera's pose is
    lost) are smoothed over the gaps, fitted on the frames' times (no bias where the gaps are uneven);
    a gap longer than half the window, or a break, is not smoothed over."""
    rng = np.random.default_rng(3)
    frames = np.flatnonzero(rng.random(300) > 0.35)  # a third of the frames missed, single and in runs
    truth = np.stack([0.0001 * (frames - 150.0) ** 2, 0.01 * frames], axis=1)
    noisy = truth + rng.normal(0, 0.003, truth.shape)
    res = smooth_series(noisy, frames, 15) - truth
    assert np.all(np.abs(res.mean(axis=0)) < 0.001)  # a lag of one frame would bias the ramp by 0.01
    assert np.all(res.std(axis=0) < 0.5 * (noisy - truth).std(axis=0))
    step = np.where(np.arange(40) < 20, 0.0, 1.0)[:, None]  # a jump across a long gap, then a break
    gap = np.concatenate([np.arange(20), np.arange(30, 50)])
    assert np.allclose(smooth_series(step, gap, 9), step)
    assert np.allclose(smooth_series(step, np.arange(40), 9, breaks=[20]), step)


def test_hampel_replaces_a_single_outlier():
    """One big spike is replaced by the local median; elsewhere nothing moves by more than the noise."""
    rng = np.random.default_rng(1)
    x = np.stack([np.sin(np.linspace(0, 3, 100)), np.linspace(0, 1, 100)], axis=1) + rng.normal(0, 0.01, (100, 2))
    spiked = x.copy()
    spiked[40, 0] += 1.0
    out = hampel(spiked)
    assert abs(out[40, 0] - x[40, 0]) < 0.05
    others = np.ones(x.shape, bool)
    others[40, 0] = False
    assert np.all(np.abs(out - x)[others] < 0.04)  # 4 sigma of the noise


def _poses(positions, rotvecs):
    T = np.tile(np.eye(4), (len(positions), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rotvecs).as_matrix()
    T[:, :3, 3] = positions
    return T


def test_smooth_poses_keeps_rotations_orthonormal():
    """Smoothed noisy rotations stay proper rotations and get closer to the true ones."""
    rng = np.random.default_rng(2)
    m = 60
    rv = np.outer(np.linspace(0, 1.5, m), [0.3, 0.8, 0.5])
    noisy = _poses(rng.normal(0, 0.002, (m, 3)), rv + rng.normal(0, 0.02, (m, 3)))
    out = smooth_poses(noisy, np.arange(m), window=9)
    R = out[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1)
    truth = Rotation.from_rotvec(rv)
    err_in = (Rotation.from_matrix(noisy[:, :3, :3]) * truth.inv()).magnitude()
    err_out = (Rotation.from_matrix(R) * truth.inv()).magnitude()
    assert err_out.mean() < 0.7 * err_in.mean()


def test_smooth_poses_smooths_rotations_over_their_own_window():
    """A slowly turning pinch with its jaw axis noisy (the fingertips close together) and its position
    clean: a longer rotation window takes more of the rotation's noise and leaves the positions as the
    position window has them."""
    rng = np.random.default_rng(3)
    m = 150
    rv = np.outer(np.linspace(0, 0.5, m), [0.0, 1.0, 0.0])  # 29 deg over 5 s at 30 fps
    p = np.outer(np.linspace(0, 1, m) ** 2, [0.2, 0.0, 0.1])
    noisy = _poses(p, rv + rng.normal(0, 0.2, (m, 3)))
    frames, truth = np.arange(m), Rotation.from_rotvec(rv)
    short = smooth_poses(noisy, frames, window=25)
    long = smooth_poses(noisy, frames, window=25, rotation_window=49)
    err = lambda T: (Rotation.from_matrix(T[:, :3, :3]) * truth.inv()).magnitude().mean()  # noqa: E731
    assert err(long) < 0.8 * err(short)
    assert np.array_equal(long[:, :3, 3], short[:, :3, 3])


def test_smooth_poses_does_not_smooth_across_a_break():
    """A position and rotation step exactly at a break frame stays a sharp step; without the break it is blurred."""
    m = 40
    p = np.zeros((m, 3))
    p[20:, 0] = 0.1
    rv = np.zeros((m, 3))
    rv[20:, 2] = np.radians(30)
    T = _poses(p, rv)
    frames = np.arange(100, 100 + m)
    out = smooth_poses(T, frames, window=9, breaks=[120])
    assert np.allclose(out[:, :3, 3], p, atol=1e-9) and np.allclose(out[:, :3, :3], T[:, :3, :3], atol=1e-9)
    blurred = smooth_poses(T, frames, window=9)
    assert abs(blurred[19, 0, 3]) > 0.005 and abs(blurred[20, 0, 3] - 0.1) > 0.005


def test_directional_actions_recover_a_constant_twist():
    """v and w of a constant twist at each sample with a next frame; zeros before a gap and at the end."""
    fps, v, w = 30.0, np.array([0.1, -0.05, 0.02]), np.array([0.4, 0.2, -0.6])
    frames = np.r_[np.arange(10), np.arange(13, 20)]
    T = np.tile(np.eye(4), (len(frames), 1, 1))
    R, p = Rotation.from_rotvec([0.3, -0.2, 1.0]), np.array([0.2, 0.0, 0.5])
    for i, f in enumerate(frames):
        t = f / fps
        T[i, :3, :3] = (Rotation.from_rotvec(w * t) * R).as_matrix()  # R(t) = exp(w t) R0
        T[i, :3, 3] = p + v * t
    closed = (frames >= 5) & (frames < 15)
    a = directional_actions(T, frames, fps, closed)
    moving = np.r_[np.arange(9), np.arange(10, 16)]
    assert np.allclose(a[moving, :3], v, atol=1e-9) and np.allclose(a[moving, 3:6], w, atol=1e-9)
    assert np.all(a[[9, 16], :6] == 0)  # before the gap and at the end
    assert np.array_equal(a[:, 6], closed.astype(float))


def test_window_velocities_are_the_twist_across_missed_frames_and_steadier_than_differences():
    """A constant twist: exact at every sample, those before a gap too; on a jittered pose, the
    slope's speed errs far less than a frame-to-frame difference's."""
    fps, v, w = 30.0, np.array([0.1, -0.05, 0.02]), np.array([0.4, 0.2, -0.6])
    frames = np.r_[np.arange(40), np.arange(43, 80)]
    T = np.tile(np.eye(4), (len(frames), 1, 1))
    R = Rotation.from_rotvec([0.3, -0.2, 1.0])
    for i, f in enumerate(frames):
        T[i, :3, :3] = (Rotation.from_rotvec(w * f / fps) * R).as_matrix()
        T[i, :3, 3] = v * f / fps
    vel = window_velocities(T, frames, fps, half=4)
    assert np.allclose(vel[:, :3], v, atol=1e-9) and np.allclose(vel[:, 3:], w, atol=1e-6)
    noisy = T.copy()
    noisy[:, :3, 3] += np.random.default_rng(0).normal(0, 0.002, (len(T), 3))  # 2 mm of jitter
    slope = np.linalg.norm(window_velocities(noisy, frames, fps, half=4)[:, :3] - v, axis=1)
    diff = np.linalg.norm(directional_actions(noisy, frames, fps, np.zeros(len(T)))[:-1, :3] - v, axis=1)
    assert np.median(slope) < np.median(diff) / 4
