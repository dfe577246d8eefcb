"""Trajectories of poses over time: outlier removal, zero-lag smoothing, directional actions."""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from egoshot import geometry as geo


def runs(frames: np.ndarray, breaks: np.ndarray | list[int] = ()) -> list[slice]:
    """Slices of ``frames`` (sorted recording frames) that are contiguous and do not cross a break.

    A break at frame b starts a new run at the first sample with frame >= b, so that smoothing never
    mixes samples from before and after an event.
    """
    cut = np.flatnonzero(np.diff(frames) > 1) + 1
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


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Centred (zero-lag) Savitzky-Golay smoothing of (T, D) samples; short runs are left as they are."""
    w = min(window, len(x) if len(x) % 2 else len(x) - 1)
    if w < 5:
        return x.copy()
    return savgol_filter(x, w, 2, axis=0, mode="interp")


def smooth_poses(T: np.ndarray, frames: np.ndarray, window: int, breaks=()) -> np.ndarray:
    """(M, 4, 4) poses smoothed within each run: positions by Hampel + Savitzky-Golay, rotations as
    sign-continuous quaternions smoothed the same way and renormalised."""
    out = T.copy()
    for run in runs(frames, breaks):
        p = smooth(hampel(T[run, :3, 3]), window)
        q = Rotation.from_matrix(T[run, :3, :3]).as_quat()
        flip = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1, 1))
        q[1:] *= flip[:, None]
        q = smooth(q, window)
        out[run, :3, :3] = Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True)).as_matrix()
        out[run, :3, 3] = p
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
