"""Trajectories of poses over time: outlier removal, zero-lag smoothing, directional actions."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from egoshot import geometry as geo


def runs(frames: np.ndarray, breaks: np.ndarray | list[int] = (), max_gap: int = 1) -> list[slice]:
    """Slices of ``frames`` (sorted recording frames) without a jump over ``max_gap`` frames (1: contiguous)
    and without crossing a break.

    A break at frame b starts a new run at the first sample with frame >= b, so that smoothing never
    mixes samples from before and after an event.
    """
    cut = np.flatnonzero(np.diff(frames) > max_gap) + 1
    cut = np.union1d(cut, np.searchsorted(frames, np.asarray(breaks, int)))
    edges = np.unique(np.concatenate([[0], cut, [len(frames)]])).astype(int)
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def hampel(x: np.ndarray, window: int = 7, n_sigmas: float = 3.0) -> np.ndarray:
    """``x`` (T, D) with samples far from their moving median (in MADs) replaced by that median."""
    from scipy.ndimage import median_filter

    if len(x) < 3:
        return x.copy()
    med = median_filter(x, size=(window, 1), mode="nearest")
    mad = 1.4826 * median_filter(np.abs(x - med), size=(window, 1), mode="nearest")
    out = x.copy()
    bad = np.abs(x - med) > n_sigmas * np.maximum(mad, 1e-9)
    out[bad] = med[bad]
    return out


def smooth(x: np.ndarray, window: int, t: np.ndarray | None = None) -> np.ndarray:
    """Centred (zero-lag) smoothing of (T, D) samples taken at frames ``t`` (default 0, 1, ...): each
    becomes the value at its frame of the least-squares quadratic through the samples within
    window / 2 frames of it -- Savitzky-Golay, on the frames' times, so that frames missed between
    samples neither shorten the window nor bend the fit.  Short runs are left as they are."""
    t = np.arange(len(x)) if t is None else np.asarray(t, float)
    out = np.array(x, float)
    if len(x) < 5:
        return out
    for i in range(len(x)):
        near = np.flatnonzero(np.abs(t - t[i]) <= window // 2)
        if len(near) >= 5:  # a quadratic through fewer would follow the noise
            A = np.vander(t[near] - t[i], 3)
            out[i] = np.linalg.lstsq(A, x[near], rcond=None)[0][-1]
    return out


def smooth_series(x: np.ndarray, frames: np.ndarray, window: int, breaks=()) -> np.ndarray:
    """(M, D) samples at recording ``frames`` with outliers removed (Hampel) and smoothed, within each
    stretch between ``breaks``; a stretch runs over gaps of missed frames shorter than half the window."""
    out = np.array(x, float)
    for run in runs(frames, breaks, max_gap=window // 2):
        out[run] = smooth(hampel(out[run]), window, frames[run])
    return out


def smooth_poses(T: np.ndarray, frames: np.ndarray, window: int, breaks=(),
                 rotation_window: int | None = None) -> np.ndarray:
    """(M, 4, 4) poses at recording ``frames`` smoothed as ``smooth_series`` does: positions, and
    rotations as sign-continuous quaternions, renormalised, over ``rotation_window`` frames (default
    ``window``) within the same stretches."""
    out = T.copy()
    for run in runs(frames, breaks, max_gap=window // 2):
        p = smooth(hampel(T[run, :3, 3]), window, frames[run])
        q = Rotation.from_matrix(T[run, :3, :3]).as_quat()
        flip = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1, 1))
        q[1:] *= flip[:, None]
        q = smooth(hampel(q), rotation_window or window, frames[run])
        out[run, :3, :3] = Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)).as_matrix()
        out[run, :3, 3] = p
    return out


def window_velocities(T: np.ndarray, frames: np.ndarray, fps: float, half: int) -> np.ndarray:
    """(M, 6): each sample's linear and angular velocity (in the frame of ``T``), the least-squares slope
    of its position and of its rotation (as rotation vectors from its own) over the samples within
    ``half`` frames of it, on the frames' times.  A finite difference follows a noisy pose's jitter (a
    hand held still reads 0.07 m/s and 1.5 rad/s) and is undefined across frames missed; the slope is
    neither.  A sample with no other within ``half`` frames has zero velocity."""
    t = np.asarray(frames, float) / fps
    out = np.zeros((len(T), 6))
    for i in range(len(T)):
        near = np.flatnonzero(np.abs(frames - frames[i]) <= half)
        if len(near) < 2:
            continue
        dt = t[near] - t[i]
        A = np.column_stack([dt, np.ones_like(dt)])
        turn = Rotation.from_matrix(T[near, :3, :3] @ T[i, :3, :3].T).as_rotvec()
        out[i] = np.linalg.lstsq(A, np.hstack([T[near, :3, 3], turn]), rcond=None)[0][0]
    return out


def directional_actions(T: np.ndarray, frames: np.ndarray, fps: float, closed: np.ndarray) -> np.ndarray:
    """(M, 7): the motion from each sample to the next per second -- linear velocity and angular
    velocity (both in the object frame, the frame of ``T``) -- and the gripper status (1 = closed).

    The last sample, and a sample followed by a gap where the hand was not seen, have zero velocity.
    """
    out = np.zeros((len(T), 7))
    out[:, 6] = closed
    dt = np.diff(frames) / fps
    nxt = np.flatnonzero(np.diff(frames) == 1)
    out[nxt, :3] = (T[nxt + 1, :3, 3] - T[nxt, :3, 3]) / dt[nxt, None]
    for i in nxt:  # R_{i+1} = exp(w dt) R_i, w in the object frame
        out[i, 3:6] = geo.matrix_to_axis_angle(T[i + 1, :3, :3] @ T[i, :3, :3].T) / dt[i]
    return out
