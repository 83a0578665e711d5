"""The paper's Fig. 3 for a door plan: base and gripper position and orientation against time.

Orientation is drawn as roll/pitch/yaw (R = Rz(yaw) Ry(pitch) Rx(roll), unwrapped over time); Euler angles are
used here for the plot only. Phase boundaries are vertical lines. With tracked poses, their tracking errors (the
controller's position error of each frame, ``||p_reference - p_measured||``) can go in a third row, in mm, with
their RMS and maximum. Matplotlib's Agg backend, no display needed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True)
class Tracked:
    """What was tracked, on the plan's clock: times (N,), base and gripper poses (N, 4, 4) and their tracking
    errors (N,) in metres; any of the four may be None."""

    t: np.ndarray
    base: np.ndarray | None = None
    gripper: np.ndarray | None = None
    base_error: np.ndarray | None = None
    gripper_error: np.ndarray | None = None

    @property
    def has_errors(self) -> bool:
        return self.base_error is not None or self.gripper_error is not None


def tracked_arrays(tracked: Any) -> Tracked:
    """Check ``tracked``: a mapping with ``t``, ``base``, ``gripper`` (and optionally ``base_error``,
    ``gripper_error``: metres, finite, >= 0), or the tuple (t, base, gripper). ValueError names what is wrong."""
    if isinstance(tracked, Mapping):
        unknown = sorted(set(tracked) - {"t", "base", "gripper", "base_error", "gripper_error"})
        if unknown:
            raise ValueError(f"tracked has unknown entries {unknown}")
        t, base, grip = tracked.get("t"), tracked.get("base"), tracked.get("gripper")
        errors = tracked.get("base_error"), tracked.get("gripper_error")
    elif isinstance(tracked, Sequence) and len(tracked) == 3:
        t, base, grip = tracked
        errors = None, None
    else:
        raise ValueError("tracked must be a mapping with 't', 'base', 'gripper' or a (t, base, gripper) tuple")
    if t is None:
        raise ValueError("tracked needs its times 't'")
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or not np.isfinite(t).all():
        raise ValueError(f"tracked times must be a finite 1-D array, got shape {t.shape}")
    poses = []
    for name, X in (("base", base), ("gripper", grip)):
        if X is None:
            poses.append(None)
            continue
        X = np.asarray(X, dtype=float)
        if X.shape != (len(t), 4, 4):
            raise ValueError(f"tracked {name} poses must have shape ({len(t)}, 4, 4), got {X.shape}")
        poses.append(X)
    errs = []
    for name, e in zip(("base_error", "gripper_error"), errors):
        if e is None:
            errs.append(None)
            continue
        e = np.asarray(e, dtype=float)
        if e.shape != t.shape:
            raise ValueError(f"tracked {name} must have one value per time, shape {t.shape}, got {e.shape}")
        if not (np.isfinite(e).all() and (e >= 0.0).all()):
            raise ValueError(f"tracked {name} must be finite distances >= 0 (metres)")
        errs.append(e)
    return Tracked(t, poses[0], poses[1], errs[0], errs[1])


def plot_plan(door_plan: DoorPlan, path: str | Path, tracked: Any = None, samples: int = 1000) -> Path:
    """Draw ``door_plan`` (and optionally ``tracked`` poses) to ``path`` (PNG, SVG, PDF by suffix).

    ``tracked``: {"t": (N,), "base": (N, 4, 4), "gripper": (N, 4, 4)} (either pose array may be None), or
    the tuple (t, base, gripper); drawn dashed over the plan. With ``base_error`` and/or ``gripper_error`` (N,)
    (metres) in the mapping, a third row draws them in mm. Returns the path written.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    path = Path(path)
    base_traj, grip_traj = door_plan.trajectories()
    t = np.linspace(0.0, door_plan.duration, samples)
    planned = {"base": base_traj.sample(t)[0], "gripper": grip_traj.sample(t)[0]}
    track = tracked_arrays(tracked) if tracked is not None else None
    rows = 3 if track is not None and track.has_errors else 2

    fig, axes = plt.subplots(rows, 2, figsize=(13, 3.75 * rows), sharex=True, constrained_layout=True)
    for col, frame in enumerate(("base", "gripper")):
        X = planned[frame]
        ax_p, ax_r = axes[0, col], axes[1, col]
        for i, (lab, c) in enumerate(zip("xyz", _COLORS)):
            ax_p.plot(t, X[:, i, 3], color=c, label=f"{lab} plan")
        for i, (lab, c) in enumerate(zip(("roll", "pitch", "yaw"), _COLORS)):
            ax_r.plot(t, np.degrees(rpy(X)[:, i]), color=c, label=f"{lab} plan")
        if track is not None:
            tt = track.t
            Y = getattr(track, frame)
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
        panels = [ax_p, ax_r]
        if rows == 3:
            ax_e = axes[2, col]
            e = getattr(track, f"{frame}_error")
            if e is not None and len(e):
                ax_e.plot(track.t, e * 1e3, color="k", lw=1.0, label=f"{frame} error")
                ax_e.set_title(f"{frame} tracking error: RMS {np.sqrt(np.mean(e ** 2)) * 1e3:.1f} mm, "
                               f"max {e.max() * 1e3:.1f} mm")
            else:
                ax_e.set_title(f"{frame} tracking error: not given")
            ax_e.set_ylabel("mm")
            panels.append(ax_e)
        panels[-1].set_xlabel("t (s)")
        for ax in panels:
            for ph in door_plan.phases[1:]:
                ax.axvline(ph.t_start, color="0.5", ls=":", lw=0.8)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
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
