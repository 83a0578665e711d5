"""The paper's Fig. 3 for a door plan: base and gripper position and orientation against time.

Orientation is drawn as roll/pitch/yaw (R = Rz(yaw) Ry(pitch) Rx(roll), unwrapped over time); Euler angles are
used here for the plot only. Phase boundaries are vertical lines. Matplotlib's Agg backend, no display needed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .door import DoorPlan

_COLORS = ("tab:red", "tab:green", "tab:blue")


def rpy(poses: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw (rad) of (N, 4, 4) poses, with R = Rz(yaw) Ry(pitch) Rx(roll), unwrapped."""
    from scipy.spatial.transform import Rotation

    ypr = Rotation.from_matrix(np.asarray(poses)[:, :3, :3]).as_euler("ZYX")
    return np.unwrap(ypr[:, ::-1], axis=0)


def _tracked_arrays(tracked: Any) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    if isinstance(tracked, Mapping):
        t, base, grip = tracked.get("t"), tracked.get("base"), tracked.get("gripper")
    elif isinstance(tracked, Sequence) and len(tracked) == 3:
        t, base, grip = tracked
    else:
        raise ValueError("tracked must be a mapping with 't', 'base', 'gripper' or a (t, base, gripper) tuple")
    t = np.asarray(t, dtype=float)
    out = []
    for name, X in (("base", base), ("gripper", grip)):
        if X is None:
            out.append(None)
            continue
        X = np.asarray(X, dtype=float)
        if X.shape != (len(t), 4, 4):
            raise ValueError(f"tracked {name} poses must have shape ({len(t)}, 4, 4), got {X.shape}")
        out.append(X)
    return t, out[0], out[1]


def plot_plan(door_plan: DoorPlan, path: str | Path, tracked: Any = None, samples: int = 1000) -> Path:
    """Draw ``door_plan`` (and optionally ``tracked`` poses) to ``path`` (PNG, SVG, PDF by suffix).

    ``tracked``: {"t": (N,), "base": (N, 4, 4), "gripper": (N, 4, 4)} (either pose array may be None), or
    the tuple (t, base, gripper); drawn dashed over the plan. Returns the path written.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    path = Path(path)
    base_traj, grip_traj = door_plan.trajectories()
    t = np.linspace(0.0, door_plan.duration, samples)
    planned = {"base": base_traj.sample(t)[0], "gripper": grip_traj.sample(t)[0]}
    track = _tracked_arrays(tracked) if tracked is not None else None

    fig, axes = plt.subplots(2, 2, figsize=(13, 7.5), sharex=True, constrained_layout=True)
    for col, frame in enumerate(("base", "gripper")):
        X = planned[frame]
        ax_p, ax_r = axes[0, col], axes[1, col]
        for i, (lab, c) in enumerate(zip("xyz", _COLORS)):
            ax_p.plot(t, X[:, i, 3], color=c, label=f"{lab} plan")
        for i, (lab, c) in enumerate(zip(("roll", "pitch", "yaw"), _COLORS)):
            ax_r.plot(t, np.degrees(rpy(X)[:, i]), color=c, label=f"{lab} plan")
        if track is not None:
            tt, tb, tg = track
            Y = tb if frame == "base" else tg
            if Y is not None:
                for i, (lab, c) in enumerate(zip("xyz", _COLORS)):
                    ax_p.plot(tt, Y[:, i, 3], color=c, ls="--", lw=1.0, label=f"{lab} tracked")
                ang = np.degrees(rpy(Y))
                for i, (lab, c) in enumerate(zip(("roll", "pitch", "yaw"), _COLORS)):
                    ax_r.plot(tt, ang[:, i], color=c, ls="--", lw=1.0, label=f"{lab} tracked")
        # keypoints
        kp = getattr(door_plan, frame)
        ax_p.plot(kp.times, kp.poses[:, :3, 3], "k.", ms=4)
        ax_p.set_title(f"{frame} position", pad=22)
        ax_p.set_ylabel("m")
        ax_r.set_title(f"{frame} orientation (roll/pitch/yaw, plot only)")
        ax_r.set_ylabel("deg")
        ax_r.set_xlabel("t (s)")
        for ax in (ax_p, ax_r):
            for ph in door_plan.phases[1:]:
                ax.axvline(ph.t_start, color="0.5", ls=":", lw=0.8)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, ncol=2, loc="best")
        for ph in door_plan.phases:
            ax_p.text(0.5 * (ph.t_start + ph.t_end), 1.0, ph.name.replace("_", " "), transform=ax_p.get_xaxis_transform(),
                      ha="center", va="bottom", fontsize=7, rotation=20)
    fig.suptitle(f"door plan: open to {np.degrees(door_plan.door_angle):.0f} deg, handle {door_plan.handle_angle:.2f} rad",
                 y=1.04)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
