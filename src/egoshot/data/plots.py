"""PNGs for people, written into a demo's ``plots/`` folder.

``trajectory.png``  the gripper's path in the interactive object's frame, with the object's cloud and the events.
``signals.png``     hand speed, angular speed and hand-object distance over time, with events, change points,
                    interaction segments and the frames where the hand was not seen.
``keyframes.png``   a contact sheet of labelled frames (only when some are given).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator, ScalarFormatter
from mpl_toolkits.mplot3d.art3d import Line3DCollection

from egoshot.data.demo import Demo
from egoshot.visualize import contact_sheet, save_png

CLOSE_MM = 5.0  # hand-object distance under which the gripper closes
EVENT_COLORS = {"close": "tab:green", "open": "tab:red"}
SEGMENT_COLOR = "gold"
MAX_CLOUD_POINTS = 4000


def write_demo_plots(demo: Demo, folder: Path, keyframes: list[tuple[str, np.ndarray]] = ()) -> list[Path]:
    """Write the demo's figures into ``folder`` (created); return the paths written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / "trajectory.png", folder / "signals.png"]
    _trajectory_figure(demo).savefig(paths[0], dpi=110, bbox_inches="tight")
    _signals_figure(demo).savefig(paths[1], dpi=110)
    if keyframes:
        labels, images = zip(*keyframes)
        paths.append(folder / "keyframes.png")
        save_png(paths[-1], contact_sheet(list(images), list(labels), columns=min(4, len(images))))
    return paths


def _trajectory_figure(demo: Demo) -> Figure:
    p = demo.T_obj_gripper[:, :3, 3]
    fig = Figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    cloud = demo.clouds.get("object")
    if cloud is not None and len(cloud):
        step = -(-len(cloud) // MAX_CLOUD_POINTS)
        ax.scatter(*cloud[::step].T, s=2, c="0.55", alpha=0.5, label="object cloud")
    path = Line3DCollection(np.stack([p[:-1], p[1:]], axis=1), cmap="viridis",
                            linewidths=np.where(demo.closed[1:], 4.0, 1.5))
    path.set_array(demo.timestamps[1:])
    ax.add_collection3d(path)
    fig.colorbar(path, ax=ax, shrink=0.6, pad=0.1, label="time (s)")
    for kind, marker in (("close", "^"), ("open", "v")):
        frames = [e["frame"] for e in demo.events if e["event"] == kind]
        ix = np.clip(np.searchsorted(demo.frames, frames), 0, len(p) - 1)
        ax.scatter(*p[ix].T, s=80, marker=marker, c=EVENT_COLORS[kind], edgecolors="k", depthshade=False,
                   label=f"{kind} event")
    ax.scatter(*p[0], s=40, marker="o", c="k", depthshade=False, label="start")
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title="Gripper trajectory in the object frame")
    ax.set_aspect("equal")
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(5))
    handles, _ = ax.get_legend_handles_labels()
    handles += [Line2D([], [], color="0.3", lw=1.5, label="gripper open"),
                Line2D([], [], color="0.3", lw=4.0, label="gripper closed")]
    ax.legend(handles=handles, loc="upper left", fontsize="small")
    return fig


def _signals_figure(demo: Demo) -> Figure:
    t = np.arange(demo.n_frames) / demo.fps
    signals = (
        ("v (m/s)", np.linalg.norm(demo.actions[:, :3], axis=1)),
        ("ω (rad/s)", np.linalg.norm(demo.actions[:, 3:6], axis=1)),
        ("d (mm)", demo.distance * 1000.0),
    )
    fig = Figure(figsize=(10, 7), layout="constrained")
    axes = fig.subplots(len(signals), 1, sharex=True)
    hidden = _runs(~demo.hand_visible)
    for ax, (label, values) in zip(axes, signals):
        per_frame = np.full(demo.n_frames, np.nan)  # NaN where the hand was not seen: the line breaks
        per_frame[demo.frames] = values
        ax.plot(t, per_frame, color="tab:blue", lw=1.2)
        ax.axhline(0, color="0.5", lw=0.8)  # also keeps 0 in view
        for a, b in hidden:
            ax.axvspan((a - 0.5) / demo.fps, (b - 0.5) / demo.fps, color="0.85", lw=0)
        for s in demo.segments:
            ax.axvspan(s["start"] / demo.fps, s["goal"] / demo.fps, color=SEGMENT_COLOR, alpha=0.2, lw=0)
        for f in demo.change_points:
            ax.axvline(f / demo.fps, color="0.4", ls=":", lw=1)
        for e in demo.events:
            ax.axvline(e["frame"] / demo.fps, color=EVENT_COLORS[e["event"]], lw=1.5)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].axhline(CLOSE_MM, color="k", ls="--", lw=1)
    axes[-1].set_yscale("symlog", linthresh=10.0)  # linear near the threshold, logarithmic far from the object
    axes[-1].yaxis.set_major_formatter(ScalarFormatter())
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Hand signals over time")
    fig.legend(handles=[
        Line2D([], [], color="tab:green", lw=1.5, label="close"),
        Line2D([], [], color="tab:red", lw=1.5, label="open"),
        Line2D([], [], color="0.4", ls=":", label="change point"),
        Line2D([], [], color="k", ls="--", lw=1, label=f"close threshold ({CLOSE_MM:g} mm)"),
        Patch(color=SEGMENT_COLOR, alpha=0.2, label="interaction segment"),
        Patch(color="0.85", label="hand not seen"),
    ], loc="outside lower center", ncol=6, fontsize="small")
    return fig


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where ``mask`` is True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2]))
