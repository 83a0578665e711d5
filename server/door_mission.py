"""The door mission, end to end: ``quadmanip mission door`` (registered in :data:`server.mission.MISSIONS`).

The robot starts in front of the closed, latched door. Key poses come from :func:`planner.door.door_plan`,
computed from the door's geometry only (:class:`models.DoorGeometry`: pose, width, handle position), as a
perception system would report it; the springs, damping and latch stay unknown to the planner and the
controller. The phases of the plan are executed one at a time as ``cmd/keypoints`` commands (times relative to
the moment the previous phase's condition held), and each phase ends on a condition on the measured state:

=============  ===================================================================  ==========================
phase          done when                                                            on failure
=============  ===================================================================  ==========================
approach       base within 5 cm / 5 deg of the stance                               fail (timeout)
grasp          the ``grasp`` weld engaged after closing (fingers around the lever)   re-approach, re-grasp (x2)
turn_handle    handle within ``TURN_TOLERANCE`` of the planned turn, grasp engaged   re-approach, re-grasp (x2)
push_open      1) the hand alone cracks the door open to ``CRACK_OPEN`` (base        hand pushing
               standing; the door must reach half of it: the latch let go); 2) the    ``LATCHED_PUSH_N`` on a
               plan's walking push from there: door >= planned - 5 deg, grasp held   door still closed: re-grasp
                                                                                    further out on the lever
                                                                                    (``LATCHED_GRASP_ALONG``),
                                                                                    turn again (once); else
                                                                                    fail ("did not open")
rotate_base    turn planned: base yaw within 6 deg of it, door still >= 70 deg;       fail (timeout)
               none (the mission's plan): standing still, the door leant back to
               ``LEAN_GAP`` from the body, within 5 deg of that angle, grasp held
release        handle turned back up, gripper open, weld released, backed off: the  fail
               hand ``RELEASE_CLEARANCE`` or more from the lever's axis
walk_through   base past the door plane by the planned distance                      fail (timeout)
=============  ===================================================================  ==========================

After the turn, the push keeps the lever at the handle angle measured then (the hand lags the handle spring).

Each phase has a timeout of its planned duration + :attr:`DoorMission.grace` seconds of sim time.

The grasp is a weld (see :func:`models.engage_grasp`): :class:`DoorSimulation` engages it when the gripper has
been commanded closed for ``GRASP_SETTLE`` s and the closed fingers are actually around the lever, and releases
it when the gripper is commanded open, or when its force exceeds ``GRASP_BREAK_N`` (the grasp slipped). Its
constraint force counts as gripper force (``state.gripper_force``). The weld's force on the hand, as a wrist
force sensor would report it, is the controller's hand force (``WholeBodyController.set_hand_force``): the
trunk leans against the held door instead of being pushed towards the jamb (``HAND_LOAD_BALANCE``).

The report holds DESIGN's "Mission metrics", computed by :func:`metrics_from_states` from the 100 Hz states,
the very states that ``--record`` writes, so a recording reproduces the report's figures.

:class:`DoorMission` drives an embedded :class:`DoorSimulation` by default; with ``remote`` (``quadmanip mission
door --connect EP``), a sim node's door world on the bus, in lock step (:mod:`server.door_bus`): the same
commands at the same ticks, the same states, the same report.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np
import pinocchio as pin

import models
from planner import door as door_planner
from planner.se3 import level_pose
from server import bus
from server import mission as mission_mod
from server.mission import CLOSE_WINDOW, CLOSED_DEG, FALL_HEIGHT, register  # one definition for all missions
from server.sim_node import Simulation, _PeakWindow

GRASP_SETTLE = 0.3  # s after the close command before the weld may engage (fingers closing)
GRASP_BREAK_N = 80.0  # N: a weld force above this means the grasp slipped: the weld lets go
# grasp_log kinds -> the events DoorSimulation publishes for them (a mission on the bus rebuilds its log from these)
GRASP_EVENTS = {"engaged": "grasp engaged", "slipped": "grasp slipped", "released": "grasp released",
                "missed": "grasp not engaged"}
STATE_HZ = 100.0
# The mission's robot: the published one (arm joints with their 0.1 N m dry friction).
MISSION_ROBOT = models.RobotParams()
# The handle turn the plan asks for (rad): the planner's largest (handle_max - 0.05 of the default door). The
# position-controlled hand lags the handle spring (measured: 0.66 rad reached for 0.95 asked with the default
# integral authority, 0.86 with TURN_INTEGRAL_LIMIT), so asking for the largest turn gets the lever past the latch.
HANDLE_TURN = 0.95
RELEASE_BACKOFF = 0.15  # m: the open hand backs off the lever this far (clear of the leaf as it settles on the body)
RELEASE_CLEARANCE = 0.03  # m: the release is done when the hand is at least this far from the lever's axis (measured
# 4.3-11.8 cm at the release's end on the 160 doors of sweep seeds 1-4, after the leaf came to rest on the body)
# m: the feet's nominal offset from the trunk's centre line for the whole mission (control.gait's default, the
# hips' 0.134, is for open ground). The held door pulls the hand sideways with 25-30 N at 0.9 m height; on the
# hips' width the robot stood on its right feet only, left feet at the 5 N minimum, and tipped over (measured,
# sweep doors 0, 7, 9, 12 of seed 1: 1 of 4 completed; at 0.19 m 3 of 4, at 0.22 m 4 of 4)
STANCE_HALF_WIDTH = 0.22
# The plan keeps planner.door's hips-wide footprint (0.30 m) for the lane, so on 0.80-0.82 m doors the wide
# stance's right feet, thigh and trunk touch the free-edge jamb during the push (380-640 N). Planned with the
# stance's own outline (door_plan(footprint=(0.65, 0.493))) the lane moves towards the hinge, and the seed-1
# sweep got worse: 19 of 40 with the planner's lane margin, 27 with 4 cm (with the 0.02 s weld), against 31.
# Instead, in a doorway narrower than NARROW_DOORWAY the stance narrows to NARROW_STANCE_HALF_WIDTH (the right
# feet then clear the jamb by about 6 cm). Measured on the six seed-1 doors below 0.85 m: 3 of 6 succeed at
# 0.22 m, 4 at 0.19 m, 5 at 0.17 m (chosen on those doors). The threshold was 0.85 m until the 0.85-0.86 m doors
# were measured: at 0.22 m the rear-right foot caught the free-edge jamb in the push on seed-3 door 1 (0.857 m)
# and on the moderate-narrow test door (0.85 m), and the robot fell; at 0.17 m all 7 such doors of seeds 1-3 and
# the test door succeed (the held-out seed-4 sweep is in the README).
NARROW_DOORWAY = 0.86
NARROW_STANCE_HALF_WIDTH = 0.17

# The walk-through ends this far to the side away from the hinge (door_plan's walk_out_side): the trunk walks out
# diagonally, away from the leaf resting on its side, instead of straight along its heading. Walking straight,
# the robot pushed the resting leaf of the widest doors further open with its rear-left foot and hip (160-250 N
# at the hip) and its rear-left swing foot dragged along the leaf: seed-2 doors 10, 16 and 33 (0.97-0.98 m) fell
# 2-3 s into the walk-through; at 0.2 m all three succeed (chosen on those doors; see the README for the sweeps)
WALK_OUT_SIDE = 0.2
# door_plan options of the mission (the browser's door preset uses them too): the largest handle turn, the
# trunk holding its heading in rotate_base (measured: turning in place with the door held tipped the robot over),
# the release's back-off and the diagonal walk-out
MISSION_PLAN: dict[str, Any] = {"handle_angle": HANDLE_TURN, "turn_base": False, "backoff": RELEASE_BACKOFF,
                                "walk_out_side": WALK_OUT_SIDE}
TURN_TOLERANCE = 0.35  # rad: turn_handle is done when the handle is within this of the planned turn
# The gripper position task's integral authority (control.tasks.FramePose.integral_limit, m/s^2), pinned for the
# mission: with 30-40 the handle turns further (0.8-0.86 rad) but the wound-up integral makes the hand pull the
# door shut when the push begins (measured -7 N m at the hinge, the weld slips at 80 N); 8 pushes it open.
GRIPPER_INTEGRAL_LIMIT = 8.0
TURN_INTEGRAL_LIMIT = 30.0  # during turn_handle only (back to GRIPPER_INTEGRAL_LIMIT when the push begins)
# push_open starts with the hand alone cracking the door open this far (rad), base standing, before the plan's
# walking push: measured, stepping at once (the plan also shifts the trunk 0.12 m sideways into the doorway lane)
# made the handle sag to the unlatch angle while the door was still below 0.6 deg, so the latch caught again.
CRACK_OPEN = math.radians(12.0)
# A crack-open whose hand pushes LATCHED_PUSH_N with the door still below LATCHED_DOOR_DEG met the latch: the turn
# stopped short of the (unknown) unlatch angle. The hand then lets go, grasps the lever again LATCHED_GRASP_ALONG
# from its pivot (plan's default 0.085 m of the 0.12 m lever: the same hand force gives 18 % more torque) and turns
# again, once. Measured (seed-1 sweep doors 21 and 34: handle spring x1.93 / x1.95, unlatch 0.78 rad): the hand
# stalls the lever at 0.75 rad and the push climbs to 67-69 N before the latch gives; grasped at 0.10 m from the
# start they open at 27-30 N, but doors 2 and 28 (0.85 m wide) then fell late in the walking push, so the outer
# grasp is only a retry.
LATCHED_PUSH_N = 32.0
LATCHED_DOOR_DEG = 0.3
LATCHED_GRASP_ALONG = 0.10
LATCHED_BACK_S = 0.3  # s: the hand stops pushing (back to where the crack-open began)
LATCHED_LET_GO_S = 1.0  # s: then takes the lever back up before letting go of it
HAND_FORCE_TAU = 0.02  # s: low-pass of the sensed hand force fed to the controller
# The trunk leans against the sensed hand force (WholeBodyController.set_hand_force, WbcConfig's default half of
# the centre-of-pressure offset). Late in the push the held door pushes the hand back and to the right with
# 25-30 N at 0.9 m; without the lean the trot stepped towards the push, the trunk swayed 10-12 cm to the right
# and a right leg caught the free-edge jamb (the walk-through and lean falls of the seed-1 and seed-2 sweeps).
# Measured on 12 doors of both sweeps (10 of them failing without it): 11 succeed with half the
# offset; with all of it the trunk moved into the opening leaf (4 of 4 failed: trunk on the door).
HAND_LOAD_BALANCE = True
HAND_LOAD_TAU = 0.3  # s: low-pass of the sensed hand force for that balance (a slow lean, not a reflex)
FEED_HAND_FORCE = 0.0  # fraction of the sensed hand force fed to the controller (measured: 1 and 0.5 destabilise the
# rigid grasp, the reaction to the arm's own push feeds back; 0: the door is an unmeasured disturbance)
# m/s: a swing foot meets the ground this fast in the mission (the controller's 0.3 is for open ground). The foot's
# impact jolts trunk, arm and the held door: measured, single-step spikes of 55-58 N in the weld at touchdowns
# during the push at 0.3 m/s (sweep doors 0, 1 of seed 1), 28-31 N at 0.1 m/s. Slower is not better: at 0.06 m/s
# the seed-1 sweep went from 35 to 31 of 40 (new 46-57 N peaks at the hand on three doors)
TOUCHDOWN_SPEED = 0.1
# Footholds off the door frame (WbcConfig.foothold_keep_out = models.frame_boxes(door), 5 cm margin): measured
# worse, the seed-1 sweep went from 35 to 31 of 40 (on 17 of 40 doors the right legs touch the free-edge jamb late
# in the push, but it is the thigh or calf of a leg under a trunk swaying 10-12 cm to the right, not a foothold
# inside the jamb). Footholds correcting the base's position error (WbcConfig.foothold_position_gain 1.5 1/s):
# 30 of 40. Both stay off.
FOOTHOLD_KEEP_OUT = False
WALK_THROUGH_PHASE_SLIP = True  # see GaitScheduler.phase_slip: only in the walk-through (measured below)
HOLD_SETTLE = 0.4  # s: standing still with the door held before it is leant back
LEAN_GAP = 0.035  # m: the held leaf stops this far from the robot's trunk or legs before the release
# rad/s of the leaf while the hand lets it swing back (the mean of a cubic time scaling: 1.5x at its middle, and a
# step of deceleration at its end that the hand must put into the door's inertia): measured 0.3 rad/s, the hand
# stopped a 36 kg leaf with 55-60 N (sweep doors 0, 6 of seed 1); 0.15 rad/s: 32-33 N
GUIDED_CLOSE_SPEED = 0.15
GUIDED_CLOSE_MIN = 0.6  # s
PUSH_MIN_LEAD = 0.5  # s: the walking push after the crack-open skips plan keypoints sooner than this
SUCCESS = {"door_deg": 75.0, "past_m": 0.5, "grip_n": 40.0}
STANCE_DEFAULT = (0.42, -0.295, 0.0)  # the plan's stance for the default door (start here: no walk to the lever)
SWEEP_RANGES = {
    "hinge_stiffness": (4.0, 14.0), "hinge_preload": (1.0, 6.0), "hinge_damping": (0.5, 5.0),
    "handle_spring_scale": (0.5, 2.0), "handle_height": (0.86, 0.95), "width": (0.8, 1.0), "mass": (15.0, 40.0),
    "unlatch_angle": (0.45, 0.8),
}


# ==============================================================================================================
# The simulation with the grasp weld
# ==============================================================================================================


def mission_stance_half_width(doorway_width: float) -> float:
    """The mission's nominal foot offset from the trunk's centre line (m) for a doorway of this width (the door's
    geometry, as perception gives it): ``STANCE_HALF_WIDTH``, or ``NARROW_STANCE_HALF_WIDTH`` below
    ``NARROW_DOORWAY``."""
    return NARROW_STANCE_HALF_WIDTH if doorway_width < NARROW_DOORWAY else STANCE_HALF_WIDTH


class DoorSimulation(Simulation):
    """A :class:`server.sim_node.Simulation` whose scene starts the robot at ``start`` = (x, y, yaw) and whose
    hand engages the ``grasp`` weld (see the module docstring), and whose controller has the mission's options
    (the stance of :func:`mission_stance_half_width` for the doorway, ``TOUCHDOWN_SPEED``, the gripper
    integral authority ``GRIPPER_INTEGRAL_LIMIT``). ``state().gripper_force`` adds the weld's
    constraint force to the finger contact forces. Robot bodies other than the feet and the hand touching the
    floor (a fall) or the door are reported once each as ``fall contact`` / ``door contact`` warning events and
    listed in :attr:`fall_contacts` / :attr:`door_contacts`; any robot body (feet and hand included) touching the
    door frame (the walls beside and above the opening: not a failure in itself, but the usual cause of one in a
    narrow doorway) as ``frame contact`` events and in :attr:`frame_contacts`.
    """

    def __init__(self, door: models.DoorParams | None = None, start: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 robot: models.RobotParams | None = None, **kw: Any) -> None:
        door = door or models.DoorParams()
        robot = robot or MISSION_ROBOT
        self.start = tuple(float(v) for v in start)
        self.fall_contacts: dict[str, float] = {}  # body -> first time it touched the floor (a fall)
        self.door_contacts: dict[str, float] = {}  # body -> first time it touched the door
        self.frame_contacts: dict[str, float] = {}  # body -> first time it touched the door frame
        self.grasp_log: list[tuple[float, str, str]] = []  # (t, engaged|slipped|released|missed, its event's detail)
        self._door_force_window = _PeakWindow(max)  # the body's force on the door, every control tick
        self._closed_since: float | None = None
        self._checked_fail = False
        self.hand_force = np.zeros(models.NV)
        self.feed_hand_force = FEED_HAND_FORCE
        self.hand_load = HAND_LOAD_BALANCE
        self.hand_load_force = np.zeros(3)  # the low-passed force on the hand for set_hand_force (world, N)
        if "controller" not in kw:
            from control.wbc import WbcConfig, WholeBodyController

            stance = mission_stance_half_width(models.door_geometry(door).width)
            keep_out = models.frame_boxes(door) if FOOTHOLD_KEEP_OUT else ()
            kw["controller"] = WholeBodyController(robot, WbcConfig(stance_half_width=stance,
                                                                       touchdown_speed=TOUCHDOWN_SPEED,
                                                                       foothold_keep_out=keep_out))
            kw["controller"].tasks["gripper"].integral_limit = GRIPPER_INTEGRAL_LIMIT
        super().__init__(door=door, robot=robot, model=models.build_scene(door, robot, start=self.start), **kw)
        m = self.model
        self._weld = m.equality(models.GRASP_WELD).id
        self._feet_set = set(self._feet)
        self._touch_forbidden = {m.geom(n).id for n in ("floor", "door_leaf", "handle_rose", "handle_lever")}
        self._frame_geoms = {m.geom(n).id for n in models.FRAME_GEOMS}
        self._body_geoms = sorted(self._robot_geoms - self._subtree_geoms(m.body("arm_base_link").id))
        self._root_dof = int(m.jnt_dofadr[m.joint("root").id])  # the free joint's first velocity coordinate

    def reset(self) -> None:
        """:meth:`Simulation.reset`; the weld is off (its ``eq_active0``) and the lever has its contacts."""
        super().reset()
        models.release_grasp(self.model, self.data)
        self._closed_since = None
        self._checked_fail = False
        self.hand_force = np.zeros(models.NV)
        self._door_force_window.clear()

    def _apply(self, cmd: bus.Command) -> None:
        """:meth:`Simulation._apply`; a commanded reset (``cmd/sim`` reset: a new run, e.g. a mission on the bus)
        also forgets this run's records: the first contacts per body (so a new run's are reported again), the
        grasp log and the low-passed hand load, as in a fresh simulation. (A reset after diverged physics keeps
        them: they are the run's history.)"""
        super()._apply(cmd)
        if isinstance(cmd, bus.SimCmd) and cmd.action == "reset":
            for seen in (self.fall_contacts, self.door_contacts, self.frame_contacts):
                seen.clear()
            self.grasp_log.clear()
            self.hand_load_force = np.zeros(3)

    def set_full_state(self, state: np.ndarray, *, reset_controller: bool = True) -> None:
        """:meth:`Simulation.set_full_state`; the lever's contacts follow the restored weld activation (only the
        finger pads while welded, see :func:`models.engage_grasp`)."""
        super().set_full_state(state, reset_controller=reset_controller)
        models.door.sync_lever_contacts(self.model, self.data)

    def _sense_tick(self) -> None:
        """The hand's interaction force, as a wrist force sensor would report it, for the controller.

        tau_w = J_w^T f_w, the weld's constraint force (MuJoCo's efc_force on the weld rows, mapped by efc_J^T)
        on the robot's degrees of freedom. Its free-joint linear part (MuJoCo's order: world frame) is the force
        on the hand, f_w; low-passed with time constant ``HAND_LOAD_TAU`` it goes to
        ``controller.set_hand_force`` (the trunk balances it, see WholeBodyController.set_hand_force), zero
        force while nothing is held. With ``feed_hand_force``, tau_w itself in Pinocchio's v order (free joint:
        linear part R^T f), low-passed with ``HAND_FORCE_TAU``, also goes to ``controller.set_external_force``.
        Neither carries a model of the door: only the force the hand feels now.
        """
        balance = getattr(self.controller, "set_hand_force", None) if self.hand_load else None
        setter = getattr(self.controller, "set_external_force", None) if self.feed_hand_force else None
        if balance is None and setter is None:
            return  # nothing to sense on the control path
        m, d = self.model, self.data
        full = np.zeros(m.nv)
        start, stop = models.door.weld_row_range(m, d, self.door_index)
        if stop > start:
            vec = np.zeros(d.nefc)
            vec[start:stop] = d.efc_force[start:stop]
            mujoco.mj_mulJacTVec(m, d, full, vec)
        dt = self.control_every / self.physics_hz
        if balance is not None:
            va = self._root_dof
            self.hand_load_force += (full[va:va + 3] - self.hand_load_force) * (dt / (HAND_LOAD_TAU + dt))
            balance(self.hand_load_force)
        if setter is not None:
            _, raw = models.to_pinocchio(m, d.qpos, full)  # a generalized force maps like a velocity here
            self.hand_force += (raw - self.hand_force) * (dt / (HAND_FORCE_TAU + dt))
            setter(self.feed_hand_force * self.hand_force if np.any(self.hand_force) else None)

    def _grasp_tick(self) -> None:
        m, d = self.model, self.data
        engaged = bool(d.eq_active[self._weld])
        closed = self.gripper_width <= 1e-6 and not (self.estop or self.damping)
        if not closed:
            self._closed_since = None
            self._checked_fail = False
            if engaged:
                models.release_grasp(m, d)
                self._grasp_event("info", "released", "gripper opened")
            return
        if self._closed_since is None:
            self._closed_since = self.t
        if engaged:
            f = models.weld_force(m, d, self.door_index)
            if f > GRASP_BREAK_N:
                models.release_grasp(m, d)
                self._grasp_event("warning", "slipped", f"weld force {f:.0f} N above {GRASP_BREAK_N:.0f} N")
            return
        if self.t - self._closed_since >= GRASP_SETTLE and not self._checked_fail:
            chk = models.grasp_check(m, d)
            if chk["ok"] and models.engage_grasp(m, d):
                self._grasp_event("info", "engaged", f"gripper {chk['axis_distance'] * 1e3:.1f} mm from the lever "
                                  f"axis, {chk['pad_contacts']} pad contacts")
            elif self.t - self._closed_since >= GRASP_SETTLE + 0.5:
                self._checked_fail = True
                self._grasp_event("warning", "missed", chk["reason"])

    def _grasp_event(self, level: str, kind: str, detail: str) -> None:
        """A change of the grasp: in :attr:`grasp_log` and as the event ``GRASP_EVENTS[kind]`` (same detail)."""
        self.grasp_log.append((self.t, kind, detail))
        self.event(level, GRASP_EVENTS[kind], detail)

    def _contact_tick(self) -> None:
        """Record robot bodies other than the feet and the hand touching the floor (:attr:`fall_contacts`, a
        fall) or the door (:attr:`door_contacts`, first time per body; their total normal force at every control
        tick goes to the states' ``body_door_force_peak``), and any robot body touching the door frame
        (:attr:`frame_contacts`, first time per body)."""
        m, d = self.model, self.data
        door_force = 0.0
        f6 = np.zeros(6)
        if not d.ncon:
            return
        robot = self._robot_geoms
        for i, (g1, g2) in enumerate(zip(d.contact.geom1.tolist(), d.contact.geom2.tolist())):
            if g1 not in robot and g2 not in robot:
                continue  # the door on its frame, the leaf on the floor: nothing of the robot's
            for a, b in ((g1, g2), (g2, g1)):
                if a not in self._robot_geoms:
                    continue
                if b in self._frame_geoms:
                    seen, what = self.frame_contacts, "frame contact"
                elif b in self._touch_forbidden and a not in self._feet_set and a not in self._hand_geoms:
                    if b == self._floor:
                        seen, what = self.fall_contacts, "fall contact"
                    else:
                        seen, what = self.door_contacts, "door contact"
                        mujoco.mj_contactForce(m, d, i, f6)
                        door_force += abs(float(f6[0]))
                else:
                    continue
                body = m.body(m.geom_bodyid[a]).name
                if body not in seen:
                    seen[body] = self.t
                    self.event("warning", what, f"{body} touches {m.geom(b).name} at t={self.t:.3f} s")
        if door_force > 0.0:
            self._door_force_window.add(door_force)

    def step(self, n: int = 1) -> None:
        """Physics steps; the grasp and the contacts are checked before every control tick."""
        for _ in range(n):
            if self.steps % self.control_every == 0:
                self._grasp_tick()
                self._contact_tick()
                self._sense_tick()
            super().step(1)

    def body_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """The robot's trunk and legs as spheres (centres (N, 3), radii (N,)) from its link geometry now
        (forward kinematics of the measured state): boxes by their 8 corners (radius 0), capsules and
        cylinders by the two end centres of their axis with their radius, spheres as they are. The arm
        (``arm_base_link`` and below) is left out."""
        m, d = self.model, self.data
        pts, rad = [], []
        for g in self._body_geoms:
            c, R, size, kind = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g], int(m.geom_type[g])
            if kind == mujoco.mjtGeom.mjGEOM_BOX:
                for sx in (-1, 1):
                    for sy in (-1, 1):
                        for sz in (-1, 1):
                            pts.append(c + R @ (size * np.array([sx, sy, sz])))
                            rad.append(0.0)
            elif kind in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
                for sz in (-1, 1):
                    pts.append(c + R[:, 2] * size[1] * sz)
                    rad.append(float(size[0]))
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                pts.append(c.copy())
                rad.append(float(size[0]))
            else:
                pts.append(c.copy())
                rad.append(float(m.geom_rbound[g]))
        return np.array(pts).reshape(-1, 3), np.array(rad)

    def _hand_force(self) -> float:
        """The contacts' force on the hand plus the grasp weld's (it counts as gripper force)."""
        return super()._hand_force() + models.weld_force(self.model, self.data, self.door_index)

    @property
    def grasped(self) -> bool:
        """Whether the weld holds the lever."""
        return bool(self.data.eq_active[self._weld])

    def state(self, rtf: float = 0.0, wall_time: float | None = None) -> bus.State:
        """:meth:`Simulation.state` with the door world's ``grasped`` and ``body_door_force_peak``."""
        st = super().state(rtf, wall_time)
        st.grasped = self.grasped
        st.body_door_force_peak = float(self._door_force_window.close(self.steps) or 0.0)
        return st


# ==============================================================================================================
# Metrics from states
# ==============================================================================================================


def _yaw(quat: list[float]) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def success_criteria(door_deg: float, past: float, fell: bool, early_contacts: dict[str, float],
                     closed_after: bool, peak_gripper_n: float, peak_arm_ratio: float) -> dict[str, bool]:
    """The issue's success criteria, each by name (all must hold)."""
    return {
        "door_opened_75deg": door_deg >= SUCCESS["door_deg"],
        "base_0p5m_past_door": past >= SUCCESS["past_m"],
        "no_fall": not fell,
        "no_body_door_contact_before_release": not early_contacts,
        "door_closed_within_10s": closed_after,
        "gripper_force_le_40n": peak_gripper_n <= SUCCESS["grip_n"],
        "arm_torques_within_limits": peak_arm_ratio <= 1.0 + 1e-9,
    }


class LiveMetrics:
    """DESIGN's mission metrics kept up to date from a stream of states (and events): what the browser shows
    while an operator runs the door preset, and what :func:`metrics_from_states` computes a report from (one
    definition of each figure).

    Per state: running maxima of ``door_angle``, ``handle_angle``, ``gripper_force`` and max |tau_arm|/limit
    (the torque the controller demanded at every control tick since the previous state,
    ``controller.tau_demand_peak``, when the state has it; else ``controller.tau_demand``, else ``tau``),
    the minimum trunk height, the last base position past the door plane (``door_distance``), and once the
    gripper has let go (``release_t``) the first state within ``CLOSE_WINDOW`` s of it with the door below
    ``CLOSED_DEG``. From events (:meth:`add_event`, the ones :class:`DoorSimulation` publishes): the release at
    "grasp released", fall, door and door-frame contacts at "fall contact" / "door contact" / "frame contact"
    ("BODY touches GEOM ...").
    """

    def __init__(self, door_distance: float = models.DoorParams().distance) -> None:
        self.door_distance = float(door_distance)
        self._arm_limits = models.effort_limits()[12:17]
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new run)."""
        self.states = 0
        self.t_first = self.t_last = math.nan
        self.door_max = self.handle_max = -math.inf
        self.min_z = math.inf
        self.past = -math.inf
        self.peak_gripper = self.peak_arm = 0.0
        self.release_t: float | None = None
        self.closed_at: float | None = None
        self.fall_contacts: dict[str, float] = {}
        self.door_contacts: dict[str, float] = {}
        self.frame_contacts: dict[str, float] = {}

    def add_state(self, s: bus.State) -> None:
        """One state (in time order)."""
        if self.states == 0:
            self.t_first = s.t
        self.states += 1
        self.t_last = s.t
        self.door_max = max(self.door_max, s.door_angle)
        self.handle_max = max(self.handle_max, s.handle_angle)
        self.min_z = min(self.min_z, s.base.position[2])
        self.past = float(s.base.position[0] - self.door_distance)
        self.peak_gripper = max(self.peak_gripper, mission_mod.peak_gripper_force(s))  # every physics step
        ratio = mission_mod.peak_arm_torque_ratio(s, self._arm_limits)  # the demanded torques, every tick
        if ratio is not None:
            self.peak_arm = max(self.peak_arm, ratio)
        if self.closed_at is None:
            self.closed_at = mission_mod.closing_time(self.release_t, s)

    def add_event(self, e: bus.Event) -> None:
        """A sim event: the release, or a body touching the floor, the door or its frame (first time per body)."""
        if e.what == "grasp released":
            self.release_t, self.closed_at = float(e.t), None
        else:
            mission_mod.note_first_contact({"fall contact": self.fall_contacts, "door contact": self.door_contacts,
                                            "frame contact": self.frame_contacts}, e)

    @property
    def fell(self) -> bool:
        """DESIGN's fall: trunk below ``FALL_HEIGHT``, or a body other than a foot or the gripper on the floor."""
        return bool(self.min_z < FALL_HEIGHT or self.fall_contacts)

    def early_contacts(self) -> dict[str, float]:
        """Door contacts of the body before the release (they fail the mission)."""
        t_rel = math.inf if self.release_t is None else self.release_t
        return {b: t for b, t in self.door_contacts.items() if t < t_rel}

    def summary(self) -> dict[str, Any]:
        """The figures so far (degrees, metres, newtons) and the success criteria."""
        if not self.states:
            raise ValueError("no states to compute metrics from")
        door_deg, handle_deg = math.degrees(self.door_max), math.degrees(self.handle_max)
        out: dict[str, Any] = {
            "door_max_angle_deg": door_deg,
            "handle_max_angle_deg": handle_deg,
            "base_past_door_m": self.past,
            "door_closed_after_release": self.closed_at is not None,
            "door_closed_s_after_release": self.closed_at,
            "fell": self.fell,
            "min_base_height_m": float(self.min_z),
            "peak_gripper_force_n": float(self.peak_gripper),
            "peak_arm_torque_ratio": float(self.peak_arm),
            "duration_s": float(self.t_last - self.t_first),
        }
        out["success_criteria"] = success_criteria(door_deg, self.past, self.fell, self.early_contacts(),
                                                   self.closed_at is not None, self.peak_gripper, self.peak_arm)
        out["success"] = bool(all(out["success_criteria"].values()))
        return out

    def markdown(self) -> str:
        """The summary as the browser's readout (a line per figure, the criteria ticked or crossed)."""
        if not self.states:
            return "no states yet"
        m = self.summary()
        c = m["success_criteria"]

        def mark(key: str) -> str:
            return "✅" if c[key] else "❌"

        closed = (f"{m['door_closed_s_after_release']:.1f} s after the release" if m["door_closed_after_release"]
                  else ("not yet" if self.release_t is not None else "not released"))
        return (f"**door max:** {m['door_max_angle_deg']:.1f}° {mark('door_opened_75deg')}  \n"
                f"**handle max:** {m['handle_max_angle_deg']:.1f}°  \n"
                f"**base past the door plane:** {m['base_past_door_m']:.2f} m {mark('base_0p5m_past_door')}  \n"
                f"**fell:** {'yes' if m['fell'] else 'no'} (trunk min {m['min_base_height_m']:.2f} m) "
                f"{mark('no_fall')}  \n"
                f"**body on the door before release:** {', '.join(self.early_contacts()) or 'none'} "
                f"{mark('no_body_door_contact_before_release')}  \n"
                f"**door frame touched by:** {', '.join(self.frame_contacts) or 'none'}  \n"
                f"**door closed:** {closed} {mark('door_closed_within_10s')}  \n"
                f"**peak gripper force:** {m['peak_gripper_force_n']:.1f} N {mark('gripper_force_le_40n')}  \n"
                f"**peak arm torque:** {100 * m['peak_arm_torque_ratio']:.0f} % of its limit "
                f"{mark('arm_torques_within_limits')}  \n"
                f"**success so far:** {'yes' if m['success'] else 'no'} ({m['duration_s']:.1f} s)")


def metrics_from_states(states: list[bus.State], door: models.DoorParams, release_t: float | None,
                        fall_contacts: dict[str, float] | None = None, wall_s: float = 0.0,
                        door_contacts: dict[str, float] | None = None,
                        frame_contacts: dict[str, float] | None = None) -> dict[str, Any]:
    """DESIGN's mission metrics from the 100 Hz states (and the time the gripper let go), through
    :class:`LiveMetrics` (maxima, last position, the close after the release, the criteria), plus:

    - ``fell`` (DESIGN): trunk below ``FALL_HEIGHT`` in some state, or a body other than a foot or the gripper
      touching the floor (``fall_contacts``);
    - door contacts of bodies other than the feet and the gripper (``door_contacts``, first time per body):
      before ``release_t`` they fail the mission (the robot bumped the door while opening it); after it they are
      the leaf resting on the trunk's side as the robot walks through (the paper's way; see the README),
      reported with their peak force (the states' ``body_door_force_peak``: a state at t holds the control
      ticks in [t - 1/STATE_HZ, t), so those of states up to ``release_t`` are the ones before it);
    - ``frame_contacts``: robot bodies (feet and hand included) that touched the door frame, first time per body
      (no criterion of its own: a leg caught on a jamb is what makes a narrow doorway fail, by a fall or by not
      getting through);
    - RMSEs: sqrt(mean(error^2)) of the controller's base/gripper errors; HQP times: median and 99th
      percentile of ``controller.solve_ms``.
    """
    if not states:
        raise ValueError("no states to compute metrics from")
    live = LiveMetrics(door.distance)
    live.release_t = release_t
    live.fall_contacts = dict(fall_contacts or {})
    live.door_contacts = dict(door_contacts or {})
    live.frame_contacts = dict(frame_contacts or {})
    for s in states:
        live.add_state(s)
    out = live.summary()
    t_rel = math.inf if release_t is None else release_t
    ms = np.array([s.controller.solve_ms for s in states if s.controller.solve_ms > 0] or [0.0])
    dur = out["duration_s"]
    out.update({
        "fall_contacts": dict(live.fall_contacts),
        "door_body_contacts": dict(live.door_contacts),
        "door_body_contacts_before_release": live.early_contacts(),
        "frame_contacts": dict(live.frame_contacts),
        "peak_body_door_force_before_release_n": float(max((s.body_door_force_peak for s in states
                                                             if s.t <= t_rel), default=0.0)),
        "peak_body_door_force_after_release_n": float(max((s.body_door_force_peak for s in states
                                                            if s.t > t_rel), default=0.0)),
        "gripper_rmse_m": float(math.sqrt(np.mean([s.gripper_error ** 2 for s in states]))),
        "base_rmse_m": float(math.sqrt(np.mean([s.base_error ** 2 for s in states]))),
        "wall_s": float(wall_s),
        "realtime_factor": float(dur / wall_s) if wall_s > 0 else 0.0,
        "hqp_ms_median": float(np.median(ms)),
        "hqp_ms_p99": float(np.percentile(ms, 99)),
    })
    # the stricter wording ("only feet and gripper touch ... the door") holds only if the leaf never rests
    # on the robot after the release; reported, not required (see the README: the paper's release)
    out["only_feet_and_gripper_touch_door"] = not live.door_contacts
    return out


# ==============================================================================================================
# The mission
# ==============================================================================================================


@dataclass
class PhaseResult:
    """What one phase did: sim times, attempts, whether its condition held, and why not."""

    name: str
    t_start: float
    t_end: float = 0.0
    ok: bool = False
    attempts: int = 1
    detail: str = ""
    plan_start: float = 0.0  # the phase's start in plan time (for re-timing the tracked poses onto the plan)


class MissionFailed(Exception):
    """A phase's condition did not hold in time (after its retries)."""


class MissionStopped(MissionFailed):
    """:attr:`DoorMission.stop_requested` was set (an operator pressed Stop)."""


class LockstepLost(MissionFailed):
    """On the bus: the sim node stopped following the mission's steps (resumed, stepped or reset by another
    client, or gone)."""


def _matrix(p: bus.Pose) -> np.ndarray:
    return bus.matrix_from_pose(p.position, p.quaternion)


class DoorMission:
    """Run the door mission on an embedded :class:`DoorSimulation` (as fast as it runs).

    ``door``: the real door (its springs reach only the physics); ``start``: the robot's start (x, y, yaw);
    ``record``: an MCAP path; ``snapshots``: a folder for one PNG per phase; ``retries``: re-grasps allowed;
    ``grace``: seconds of sim time each phase may take beyond its plan; ``stop_after``: a phase name after
    which the mission stops (for partial runs and tests); ``plan_kwargs``: passed to ``door_plan``;
    ``standing_push``: instead of the plan's walking push, push the door to this angle (rad) with the base
    standing, and stop there (the part of the task that needs no stepping). ``remote``: instead of an embedded
    simulation, a sim node's door world on the bus (a :class:`server.door_bus.BusDoorWorld`; its door,
    start and robot are the node's, and ``record`` is refused: a bus recorder records the node). ``stop``: an
    Event that, once set (from any thread), ends the run at its next state (:class:`MissionStopped`).
    """

    def __init__(self, door: models.DoorParams | None = None, start: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
                 record: str | None = None, snapshots: str | None = None, progress: bool = False,
                 retries: int = 2, grace: float = 3.0, stop_after: str | None = None,
                 plan_kwargs: dict[str, Any] | None = None, robot_name: str | None = None,
                 robot: models.RobotParams | None = None, standing_push: float | None = None,
                 remote: Any = None, stop: threading.Event | None = None) -> None:
        self.remote = remote
        # set from another thread (the browser's Stop): the run fails at its next state (MissionStopped)
        self.stop_requested = stop if stop is not None else threading.Event()
        if remote is not None:
            remote.stop_requested = self.stop_requested  # also inside one long step N
            if record:
                raise ValueError("record: on the bus a recorder of the node's messages records the mission")
            door, start, robot = remote.door, remote.start, remote.robot
        self.door = door or models.DoorParams()
        self.standing_push = standing_push
        self.turn_tolerance = TURN_TOLERANCE
        self.crack_open = CRACK_OPEN
        self.held_handle = 0.0  # rad: the measured handle angle at the end of turn_handle
        self.arm_in_base = False  # after the release: the gripper holds its pose relative to the trunk
        self.robot = robot or MISSION_ROBOT
        self.start = tuple(float(v) for v in start)
        if stop_after is not None and stop_after not in door_planner.PHASES:
            raise ValueError(f"stop_after must be one of {door_planner.PHASES}, got {stop_after!r}")
        if retries < 0:
            raise ValueError(f"retries must not be negative, got {retries}")
        self.core: Any = remote if remote is not None else DoorSimulation(self.door, self.start, self.robot,
                                                                          robot_name=robot_name)
        self.sim: Any = self.core
        self.recorder = None
        if record:
            from server.recorder import SimulationRecorder

            self.recorder = SimulationRecorder(self.core, record, metadata={
                "mission": "door", "start": list(self.start)}, state_hz=STATE_HZ).start()
            self.sim = self.recorder
        self.snapshots = snapshots
        self.snapshot_states: list[tuple[str, float, list[float]]] = []
        self.progress = progress
        self.retries = int(retries)
        self.grace = float(grace)
        self.stop_after = stop_after
        self.every = max(1, int(round(self.core.physics_hz / STATE_HZ)))
        self.states: list[bus.State] = [self.core.state()]
        self.phases: list[PhaseResult] = []
        self.release_t: float | None = None
        geo = models.door_geometry(self.door)  # geometry only: what perception would give
        st = self.states[0]
        base0 = level_pose(_matrix(st.base))
        kwargs = {**MISSION_PLAN, **(plan_kwargs or {})}
        self._plan_inputs = (geo, base0, _matrix(st.gripper), kwargs)
        self.plan = self._make_plan()
        self._t_wall0 = time.perf_counter()

    # ---- driving the sim ---------------------------------------------------------------------------------
    def send(self, kind: str, cmd: Any) -> None:
        """Validate like the bus does, then apply (recorded when recording); on the bus, publish and wait for the
        node's ``applied`` record. A refusal raises :class:`server.bus.CommandError` either way."""
        if self.remote is not None:
            self.remote.send(kind, cmd)
            return
        core = self.core
        typed = core.parse_command(kind, bus.encode(cmd))
        self.sim.apply(typed)
        core.pop_events()

    def advance(self, until: Callable[[bus.State], bool], timeout: float, horizon: float | None = None) -> bool:
        """Step (one state period at a time) until ``until(state)`` or ``timeout`` s of sim time; returns whether
        the condition held. ``horizon``: a sim time before which ``until`` cannot hold (a wait for a time); on
        the bus the periods up to it go in one step command (the same states, fewer round trips)."""
        t_end = self.core.t + timeout
        period = self.every / self.core.physics_hz
        while True:
            if self.stop_requested.is_set():
                raise MissionStopped("stopped by the operator")
            st = self.states[-1]
            if until(st):
                return True
            if self.core.t >= t_end - 1e-9:
                return False
            if self.remote is not None:
                # periods whose states end at least one period before the horizon (and the timeout): none of
                # them can meet a condition that waits for the horizon; the last ones go one at a time
                k = 1 if horizon is None else max(1, math.floor((min(horizon, t_end) - st.t) / period) - 1)
                for s in self.remote.step(k * self.every, self.every):
                    self.states.append(s)
                    self._show()
                continue
            self.sim.step(self.every)
            self.core.pop_events()
            self.states.append(self.core.state())
            self._show()

    def wait(self, seconds: float) -> None:
        """Step ``seconds`` of sim time."""
        t1 = self.core.t + seconds
        self.advance(lambda s: s.t >= t1 - 1e-9, seconds + 1.0, horizon=t1)

    def _show(self) -> None:
        if not self.progress or len(self.states) % 25:
            return
        st = self.states[-1]
        name = self.phases[-1].name if self.phases else ""
        done = sum(p.ok for p in self.phases)
        n = len(door_planner.PHASES)
        bar = "#" * (3 * done) + "." * (3 * (n - done))
        sys.stderr.write(f"\r[{bar}] {name:<12} t={st.t:6.2f}s door {math.degrees(st.door_angle):5.1f} deg "
                         f"handle {st.handle_angle:4.2f} rad base x {st.base.position[0]:5.2f} m")
        sys.stderr.flush()

    def keypoints(self, t0: float, t1: float, base: bool = True, gripper: bool = True,
                  min_lead: float = 0.0) -> float:
        """Send the plan's keypoints with plan times in (t0 + min_lead, t1] (relative to now); returns the sim
        time at which they end. A frame without keypoints there holds (base: its world pose; gripper: world pose
        when the base moves is not what the plan means, so the gripper's current reference is repeated).
        ``min_lead`` drops keypoints too soon after t0 when the plan is resumed mid-phase from a state that is
        not the plan's at t0 (a keypoint 20 ms ahead and 10 cm away would ask for 5 m/s)."""
        out: dict[str, list[bus.Keypoint]] = {"base": [], "gripper": []}
        for name, path, use in (("base", self.plan.base, base), ("gripper", self.plan.gripper, gripper)):
            if not use:
                continue
            for i, tk in enumerate(path.times):
                if t0 + min_lead + 1e-9 < tk <= t1 + 1e-9:
                    p = bus.pose_from_matrix(path.poses[i])
                    out[name].append(bus.Keypoint(t=float(tk - t0), position=p.position, quaternion=p.quaternion,
                                                  mode=path.modes[i - 1]))
        if not out["base"] and not out["gripper"]:
            return self.core.t
        if out["base"] and not out["gripper"] and not self.arm_in_base:
            # keep the gripper where it is in the world (it holds a lever, or waits in front of it)
            p = self._gripper_reference()
            out["gripper"] = [bus.Keypoint(t=out["base"][-1].t, position=p.position, quaternion=p.quaternion)]
        cmd = bus.KeypointsCmd(base=out["base"], gripper=out["gripper"], mode="decoupled")
        self.send("keypoints", cmd)
        return self.core.t + max(k.t for k in out["base"] + out["gripper"])

    def _gripper_reference(self) -> bus.Pose:
        """The pose the controller tracks for the gripper now (to repeat it as a keypoint)."""
        if self.remote is not None:
            return self.remote.gripper_reference()
        return bus.pose_from_matrix(self.core._reference("gripper"))

    def _send_gripper(self, X: np.ndarray, t: float, mode: str | None = None) -> None:
        """One gripper keypoint: world pose ``X`` in ``t`` s (segment ``mode``, default the command's); the base
        holds its pose."""
        p = bus.pose_from_matrix(X)
        self.send("keypoints", bus.KeypointsCmd(gripper=[bus.Keypoint(t=t, position=p.position,
                                                                      quaternion=p.quaternion, mode=mode)]))

    def gripper(self, action: str) -> None:
        """Open or close the gripper."""
        self.send("gripper", bus.GripperCmd(action=action))

    # ---- phases ------------------------------------------------------------------------------------------
    def _begin(self, name: str) -> PhaseResult:
        ph = PhaseResult(name=name, t_start=self.core.t, plan_start=self.plan.phase(name).t_start)
        self.phases.append(ph)
        self.core.event("info", "phase", f"{name} starts")
        return ph

    def _end(self, ph: PhaseResult, ok: bool, detail: str = "") -> None:
        ph.t_end, ph.ok, ph.detail = self.core.t, ok, detail
        self.core.event("info" if ok else "error", "phase", f"{ph.name} {'done' if ok else 'FAILED'}: {detail}")
        self._snapshot(ph.name)
        if not ok:
            raise MissionFailed(f"{ph.name}: {detail}")

    def _snapshot(self, name: str) -> None:
        if self.snapshots:
            self.snapshot_states.append((name, self.core.t, self.core.get_full_state().tolist()))

    def _follow(self, t0: float, t1: float, cond: Callable[[bus.State], bool] | None = None, **kw: Any) -> bool:
        """Send (t0, t1] and step to its end; then up to ``grace`` s more until ``cond``."""
        end = self.keypoints(t0, t1, **kw)
        self.advance(lambda s: s.t >= end - 1e-9, end - self.core.t + 1.0, horizon=end)
        if cond is None:
            return True
        return self.advance(cond, self.grace)

    def run_phases(self) -> None:
        """Every phase in order (raises :class:`MissionFailed` at the first that fails)."""
        P = self.plan
        T = {p.name: (p.t_start, p.t_end) for p in P.phases}
        (t_close, _), (t_open, _) = P.gripper_events[0], P.gripper_events[1]
        geo = P.geometry
        stance = P.base.poses[1]

        # approach
        ph = self._begin("approach")
        self.gripper("open")

        def at_stance(s: bus.State) -> bool:
            X = _matrix(s.base)
            dyaw = abs(math.remainder(_yaw(s.base.quaternion) - math.atan2(stance[1, 0], stance[0, 0]), 2 * math.pi))
            return bool(np.linalg.norm(X[:2, 3] - stance[:2, 3]) < 0.05 and dyaw < math.radians(5))

        ok = self._follow(*T["approach"], cond=at_stance)
        st = self.states[-1]
        self._end(ph, ok, f"base {np.linalg.norm(_matrix(st.base)[:2, 3] - stance[:2, 3]) * 100:.1f} cm from the stance")
        if self.stop_after == "approach":
            return

        # grasp (+ turn handle; + the crack-open, which tells whether the latch let go), with re-grasps
        t_app = T["approach"][1]
        attempts = 0
        cracked = False  # the push_open phase has begun and the crack-open is done (inside the loop)
        latched_retry = self.crack_open > 0 and self.standing_push is None and self.stop_after not in (
            "grasp", "turn_handle")
        while True:
            attempts += 1
            ph = self._begin("grasp")
            ph.attempts = attempts
            self._follow(t_app, t_close)
            self.gripper("close")
            engaged = self.advance(lambda s: self.core.grasped, GRASP_SETTLE + 0.6 + P.phase("grasp").t_end - t_close)
            if not engaged:
                why = self.core.grasp_log[-1][2] if self.core.grasp_log else "no grasp"
                if self._retry(ph, attempts, f"not engaged ({why})", f"grasp attempt {attempts} missed: {why}"):
                    continue
                self._end(ph, False, f"not engaged after {attempts} attempts: {why}")
            self.wait(0.2)
            self._end(ph, True, f"engaged at attempt {attempts}")
            if self.stop_after == "grasp":
                return
            ph = self._begin("turn_handle")
            ph.attempts = attempts
            self._integral_limit(TURN_INTEGRAL_LIMIT)
            target = P.handle_angle - self.turn_tolerance
            ok = self._follow(*T["turn_handle"], cond=lambda s: s.handle_angle >= target and self.core.grasped)
            st = self.states[-1]
            if ok:
                self._end(ph, True, f"handle at {st.handle_angle:.2f} rad (plan {P.handle_angle:.2f})")
                if not latched_retry:
                    break
                self._retarget_handle(self.states[-1].handle_angle)
                ph = self._begin_push()
                # a retry is left (attempts <= retries), so _retry below always re-grasps
                retry_left = attempts <= self.retries and self.plan.grasp_along < LATCHED_GRASP_ALONG
                if self._crack(self.crack_open, stop_if_latched=retry_left):
                    cracked = True
                    break
                st = self.states[-1]
                why = (f"still latched: the hand pushed {st.gripper_force:.0f} N with the door at "
                       f"{math.degrees(st.door_angle):.1f} deg, handle at {self.held_handle:.2f} rad")
                self._let_go_of_latched_lever()
                self._retry(ph, attempts, why, f"{why}; re-grasping {LATCHED_GRASP_ALONG * 100:.0f} cm out on the "
                            "lever to turn it further", replan={"grasp_along": LATCHED_GRASP_ALONG})
                continue
            why = "grasp slipped" if not self.core.grasped else f"handle only at {st.handle_angle:.2f} rad"
            if self._retry(ph, attempts, why, f"turn attempt {attempts}: {why}"):
                continue
            self._end(ph, False, f"{why} after {attempts} attempts")
        if not cracked:
            self._retarget_handle(self.states[-1].handle_angle)
        if self.stop_after == "turn_handle":
            return

        if self.standing_push is not None:
            self._push_standing(self.standing_push)
            return

        # push open: the door angle reached
        if not cracked:
            ph = self._begin_push()
        P = self.plan  # re-planned if the lever was grasped again further out
        goal = P.door_angle - math.radians(5.0)
        t0, t1 = T["push_open"]
        if self.crack_open > 0:
            # stage 1: the hand alone cracks the door open (base standing), past where the latch could catch
            # again, still with the turn's integral authority (measured: with the push's, a handle spring x1.8
            # lifted the lever from 0.77 back to 0.58 rad, below an unlatch angle of 0.68, and the hand pushed
            # 70 N against the latch); stage 2: the plan's walking push from the plan time at which it expects
            # that angle. The crack-open is done in the grasp loop above, which re-grasps if it met the latch.
            if not cracked:
                self._crack(self.crack_open)
            st = self.states[-1]
            if st.door_angle < 0.5 * self.crack_open or not self.core.grasped:
                self._end(ph, False, f"the door did not open ({math.degrees(st.door_angle):.1f} deg after "
                          f"{st.t - ph.t_start:.1f} s; still latched, or the hand does not push), grasp "
                          f"{'held' if self.core.grasped else 'lost'}")
            frac = min(st.door_angle / P.door_angle, 0.95)  # cubic s(t) = frac -> t (bisection)
            lo, hi = t0, t1
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if float(P.planned_door_angle(mid)) / P.door_angle < frac else (lo, mid)
            t0 = lo
        self._integral_limit(GRIPPER_INTEGRAL_LIMIT)
        end = self.keypoints(t0, t1, min_lead=PUSH_MIN_LEAD if self.crack_open > 0 else 0.0)
        moved = self.advance(lambda s: s.door_angle >= math.radians(1.0) or not self.core.grasped, 0.4 * (t1 - t0))
        if not moved or not self.core.grasped:
            st = self.states[-1]
            self._end(ph, False, f"the door did not move ({math.degrees(st.door_angle):.1f} deg after "
                      f"{st.t - ph.t_start:.1f} s; still latched, or the hand does not push), grasp "
                      f"{'held' if self.core.grasped else 'lost'}")
        self.advance(lambda s: s.t >= end - 1e-9, end - self.core.t + 1.0, horizon=end)
        ok = self.advance(lambda s: s.door_angle >= goal and self.core.grasped, self.grace)
        st = self.states[-1]
        self._end(ph, ok, f"door at {math.degrees(st.door_angle):.1f} deg (plan {math.degrees(P.door_angle):.0f}), "
                  f"grasp {'held' if self.core.grasped else 'lost'}")
        if self.stop_after == "push_open":
            return

        # rotate base, holding the door
        ph = self._begin("rotate_base")
        yaw_goal = math.atan2(P.base.poses[-2][1, 0], P.base.poses[-2][0, 0])
        yaw_push = math.atan2(P.base.poses[-3][1, 0], P.base.poses[-3][0, 0])
        if abs(math.remainder(yaw_goal - yaw_push, 2 * math.pi)) < 1e-6:
            # no turn planned: stand where the push ended (the door pulls the hand; steps to square the feet
            # would cost balance, measured: a crawl step there tipped the robot with the door held)
            t_rot0, t_rot1 = T["rotate_base"]
            self._stand_here()
            self.wait(HOLD_SETTLE)
            hold = self._lean_door()
            t_left = t_rot1 - t_rot0 - HOLD_SETTLE
            if hold is not None:
                t_lean = self.core.t
                hold = self._lean_to(hold, t_rot1)
                t_left -= self.core.t - t_lean
            self.wait(max(0.3, t_left))
            st = self.states[-1]
            want = P.door_angle if hold is None else hold
            ok = abs(st.door_angle - want) < math.radians(5) and self.core.grasped
        else:
            ok = self._follow(*T["rotate_base"], cond=lambda s: abs(math.remainder(
                _yaw(s.base.quaternion) - yaw_goal, 2 * math.pi)) < math.radians(6))
            st = self.states[-1]
            ok = ok and math.degrees(st.door_angle) >= SUCCESS["door_deg"] - 5
        self._end(ph, ok, f"yaw {math.degrees(_yaw(st.base.quaternion)):.1f} deg (plan {math.degrees(yaw_goal):.1f}), "
                  f"door {math.degrees(st.door_angle):.1f} deg, grasp {'held' if self.core.grasped else 'lost'}")
        if self.stop_after == "rotate_base":
            return

        # release: handle back up, open, back off
        ph = self._begin("release")
        self._follow(T["release"][0], t_open)
        self.gripper("open")
        self.release_t = self.core.t
        # back straight off the lever (the plan's Cartesian keypoints); then, instead of the plan's Cartesian fold
        # (orientations the 5-DoF arm cannot reach on the way), hold that pose relative to the trunk. Measured on
        # 6 sweep doors: holding 4/6 succeed; folding in joint space (WholeBodyController.stow_arm) 0/6, the
        # wrist swung into the leaf resting on the front leg (150-560 N)
        t_back = max(tk for tk in P.gripper.times if tk < T["release"][1] - 1e-9)
        self._follow(t_open, t_back)
        self.arm_in_base = True
        self.send("keypoints", bus.KeypointsCmd())
        self.wait(T["release"][1] - t_back)
        st = self.states[-1]
        clear = door_planner.lever_distance(geo, st.door_angle, st.handle_angle, np.asarray(st.gripper.position))
        detail = f"gripper open, weld released, the hand {clear * 100:.1f} cm from the lever"
        if clear < RELEASE_CLEARANCE:
            detail += f" (less than {RELEASE_CLEARANCE * 100:.0f} cm: still on it)"
        if self.core.grasped:
            detail = "still welded"
        self._end(ph, not self.core.grasped and clear >= RELEASE_CLEARANCE, detail)
        if self.stop_after == "release":
            return

        # walk through
        ph = self._begin("walk_through")
        self._gait(None, phase_slip=WALK_THROUGH_PHASE_SLIP)
        beyond = float(P.base.poses[-1][0, 3] - geo.hinge_point[0])
        ok = self._follow(*T["walk_through"], cond=lambda s: s.base.position[0] - self.door.distance >= beyond - 0.1)
        st = self.states[-1]
        self._end(ph, ok, f"base {st.base.position[0] - self.door.distance:.2f} m past the door plane "
                  f"(plan {beyond:.2f})")

    def _gait(self, name: str | None, square_up: bool = True, phase_slip: bool | None = None) -> None:
        """Force the controller's gait (None: the scheduler chooses); ``square_up`` False stops without the steps
        that square the feet (see ``GaitScheduler.square_up``); ``phase_slip`` (None: unchanged) see
        ``GaitScheduler.phase_slip``. A ``cmd/controller`` command (recorded, so that a re-simulation of the
        recording does the same)."""
        self.send("controller", bus.ControllerCmd(gait=name or "auto", square_up=square_up, phase_slip=phase_slip))

    def _stand_here(self) -> None:
        """Hold the measured base pose (level, at its heading) on four feet; the gripper keeps its reference."""
        X = level_pose(_matrix(self.states[-1].base))
        p = bus.pose_from_matrix(X)
        g = self._gripper_reference()
        self.send("keypoints", bus.KeypointsCmd(base=[bus.Keypoint(t=0.3, position=p.position, quaternion=p.quaternion)],
                                                gripper=[bus.Keypoint(t=0.3, position=g.position, quaternion=g.quaternion)]))
        self._gait("stand", square_up=False)  # measured: squaring steps (a trot) with the door held tipped it over

    def _lean_door(self) -> float | None:
        """Let the held door swing back until its leaf is ``LEAN_GAP`` from the robot's trunk or legs, so that
        after the release it comes to rest on the body without a run-up (measured: released at 80 deg, the leaf
        swung 20-25 deg onto the front leg and the folding arm, 300-600 N single-tick impacts, the hand hit at
        50-190 N). Returns the hold angle (rad), or None when the leaf is already that close.

        The angle is :func:`planner.door.leaf_contact_angle` of the door's geometry and the robot's own link
        geometry now (:meth:`DoorSimulation.body_spheres`, the arm left out: it lets go and backs off). The
        release keypoints of the plan (the hold, handle up, open, back off) turn about the hinge by the change
        of angle (:meth:`_rotate_release`), so that the hand brings the door there along the handle's circle
        (one screw segment) and lets go there.
        """
        st = self.states[-1]
        pts, rad = self.core.body_spheres()
        hold = door_planner.leaf_contact_angle(self.plan.geometry, pts, rad, gap=LEAN_GAP, below=st.door_angle)
        if hold is None or hold > st.door_angle - math.radians(2.0):
            return None
        hold = max(hold, math.radians(SUCCESS["door_deg"]) * 0.5)
        self._rotate_release(hold - self.plan.door_angle)
        self.core.event("info", "lean door", f"the leaf closes to {math.degrees(hold):.1f} deg, "
                        f"{LEAN_GAP * 100:.0f} cm from the robot, before the release")
        return hold

    def _lean_to(self, hold: float, t_rot1: float) -> float:
        """Lean the held door to ``hold`` (the plan's keypoint at plan time ``t_rot1``, see :meth:`_lean_door`),
        watching the gap: if the leaf comes within ``LEAN_GAP`` of the body sooner (the trunk sways as the hand
        pulls, the hand lags its reference by 1-2 cm), it stops there: the hand holds the measured angle and the
        release keypoints turn to it. Returns the angle the door is held at."""
        P = self.plan
        geo = P.geometry
        dur = max(GUIDED_CLOSE_MIN, (self.states[-1].door_angle - hold) / GUIDED_CLOSE_SPEED)
        end = self.keypoints(t_rot1 - dur, t_rot1, base=False)

        def too_close(st: bus.State) -> bool:
            pts, rad = self.core.body_spheres()
            return door_planner.leaf_clearance(geo, pts, rad, st.door_angle) <= LEAN_GAP

        self.advance(lambda st: st.t >= end - 1e-9 or too_close(st), dur + 0.5)
        st = self.states[-1]
        if st.t < end - 1e-9:  # stopped early: hold the measured angle
            now = float(st.door_angle)
            self._send_gripper(door_planner.gripper_on_handle(geo, now, self.held_handle, P.grasp_along), 0.2)
            self._rotate_release(now - hold)
            self.core.event("info", "lean door", f"stopped at {math.degrees(now):.1f} deg: the leaf is "
                            f"{LEAN_GAP * 100:.1f} cm from the robot")
            self.wait(0.2)
            return now
        return hold

    def _rotate_release(self, delta: float) -> None:
        """Turn the plan's gripper keypoints from the end of the push to the back-off about the hinge axis by
        ``delta`` (rad): X' = [R, h - R h] X with R = exp(hinge_axis delta), h the hinge point; the segment into
        the hold becomes a screw (the arc about the hinge)."""
        P = self.plan
        g = P.gripper
        geo = P.geometry
        R = pin.exp3(geo.hinge_axis * delta)
        T_rot = np.eye(4)
        T_rot[:3, :3], T_rot[:3, 3] = R, geo.hinge_point - R @ geo.hinge_point
        t_push, t_rel1 = P.phase("push_open").t_end, P.phase("release").t_end
        poses, modes = g.poses.copy(), list(g.modes)
        for i, tk in enumerate(g.times):
            if t_push + 1e-9 < tk < t_rel1 - 1e-9:
                poses[i] = T_rot @ poses[i]
                if i >= 1 and abs(g.times[i - 1] - t_push) < 1e-9:
                    modes[i - 1] = "screw"
        self.plan = dataclasses.replace(P, gripper=dataclasses.replace(g, poses=poses, modes=modes))

    def _retarget_handle(self, handle: float) -> None:
        """Hold the lever where it is: the gripper keypoints of the push and of the base rotation become
        ``gripper_on_handle(geometry, phi, handle, along)`` for the measured handle angle instead of the
        planned one (the hand lags the handle spring; twisting the lever to the planned angle through the
        finger pads would squeeze it with large contact forces)."""
        P = self.plan
        g = P.gripper
        t_push, t_rot = P.phase("push_open").t_end, P.phase("rotate_base").t_end
        poses = g.poses.copy()
        for i, tk in enumerate(g.times):
            if abs(tk - t_push) < 1e-9 or abs(tk - t_rot) < 1e-9:
                poses[i] = door_planner.gripper_on_handle(P.geometry, P.door_angle, handle, P.grasp_along)
        self.plan = dataclasses.replace(P, gripper=dataclasses.replace(g, poses=poses))
        self.held_handle = float(handle)

    def _retry(self, ph, attempts: int, detail: str, warning: str, replan: dict[str, Any] | None = None) -> bool:
        """If retries are left: close the phase record, warn, re-approach for a new grasp, and return True.
        ``replan``: door_plan options that change for the new grasp (the plan is made again from the mission's
        start; its phase times stay the same)."""
        if attempts > self.retries:
            return False
        ph.t_end, ph.detail = self.core.t, f"{detail}; re-grasp"
        self.core.event("warning", "phase", f"{warning}; re-approaching")
        if replan:
            self.plan = self._make_plan(**replan)
        self._regrasp()
        return True

    def _make_plan(self, **options: Any) -> door_planner.DoorPlan:
        """``door_plan`` from the door's geometry and the robot's start (the mission's plan options, overridden by
        ``options``)."""
        geo, base0, grip0, kwargs = self._plan_inputs
        return door_planner.door_plan(geo, start_pose=base0, gripper_start=grip0, **{**kwargs, **options})

    def _begin_push(self) -> PhaseResult:
        """Begin the push_open phase record, the gait free to step but not to square the feet when it stops (the
        push ends holding the door)."""
        ph = self._begin("push_open")
        self._gait(None, square_up=False)
        return ph

    def _let_go_of_latched_lever(self) -> None:
        """After a crack-open met the latch: stop pushing (the wound-up integral term dropped, the hand back to
        where the push began), then let the lever back up in the hand, before the hand opens. Measured: opened at
        once, the lever sprang back through the opening fingers (47 N) and hit its stop; lowered with the integral
        term and the push still on, the hand pressed 52 N."""
        geo, along = self.plan.geometry, self.plan.grasp_along
        self._integral_limit(0.0)
        self._send_gripper(door_planner.gripper_on_handle(geo, 0.0, self.held_handle, along), LATCHED_BACK_S)
        self.wait(LATCHED_BACK_S + 0.1)
        self._send_gripper(door_planner.gripper_on_handle(geo, 0.0, 0.0, along), LATCHED_LET_GO_S)
        self.wait(LATCHED_LET_GO_S + 0.1)
        self._integral_limit(GRIPPER_INTEGRAL_LIMIT)

    def _integral_limit(self, limit: float) -> None:
        """Set the gripper position task's integral authority (m/s^2) by a ``cmd/controller`` command."""
        self.send("controller", bus.ControllerCmd(gripper_integral_limit=float(limit)))

    def _crack(self, angle: float, stop_if_latched: bool = False) -> bool:
        """The hand alone pushes the door to ``angle`` (rad) along the handle's circle (screw, eq 3), base still.
        With ``stop_if_latched``, stops (returns False) as soon as the hand pushes ``LATCHED_PUSH_N`` with the door
        still below ``LATCHED_DOOR_DEG``: it met the latch; otherwise pushes for the whole duration (True)."""
        P = self.plan
        X = door_planner.gripper_on_handle(P.geometry, angle, self.held_handle, P.grasp_along)
        dur = max(3.0, (P.phase("push_open").t_end - P.phase("push_open").t_start) * angle / P.door_angle)
        self._send_gripper(X, dur, mode="screw")
        t1 = self.core.t + dur
        closed = math.radians(LATCHED_DOOR_DEG)

        def latched(s: bus.State) -> bool:
            return stop_if_latched and s.door_angle < closed and s.gripper_force >= LATCHED_PUSH_N

        self.advance(lambda s: s.t >= t1 - 1e-9 or latched(s), dur + 1.0)
        return not latched(self.states[-1])

    def _push_standing(self, angle: float) -> None:
        """Push the door to ``angle`` (rad) with the base standing still: the gripper follows the handle's circle
        about the hinge (one screw segment, eq 3), for the arm-reach part of the push; condition: door angle
        within 3 deg of ``angle`` with the grasp held."""
        ph = self._begin("push_open")
        self._integral_limit(GRIPPER_INTEGRAL_LIMIT)
        self._crack(angle)
        goal = angle - math.radians(3.0)
        ok = self.advance(lambda s: s.door_angle >= goal and self.core.grasped, self.grace)
        st = self.states[-1]
        self._end(ph, ok, f"standing push: door at {math.degrees(st.door_angle):.1f} deg "
                  f"(target {math.degrees(angle):.0f}), grasp {'held' if self.core.grasped else 'lost'}")

    def _regrasp(self) -> None:
        """Re-approach: open, back off to the pre-grasp pose (handle up), wait for the handle to return."""
        P = self.plan
        self.gripper("open")
        self.wait(0.4)
        self._send_gripper(P.gripper.poses[1], 1.5)  # the pre-grasp pose
        self.wait(1.6)

    def finish(self) -> None:
        """After the last phase: keep simulating until the door has closed (< 5 deg) after the release, at most
        ``CLOSE_WINDOW`` s after it; then hold 0.5 s."""
        if self.release_t is None:
            return
        t_lim = self.release_t + CLOSE_WINDOW
        self.advance(lambda s: math.degrees(s.door_angle) < CLOSED_DEG or s.t >= t_lim, t_lim - self.core.t + 0.1)
        self.wait(0.5)

    def run(self) -> dict[str, Any]:
        """Run everything and return the report (DESIGN's metrics + phases, failure, plan facts). A recording is
        finished whatever happens (also on Ctrl-C); one whose writing failed fails the run."""
        try:
            report = self._run()
        finally:
            recorder, self.recorder = self.recorder, None
            if recorder is not None:
                recorder.close()
        return mission_mod.fail_if_recording_failed(report, None if recorder is None else recorder.sink)

    def _run(self) -> dict[str, Any]:
        wall0 = time.perf_counter()
        failure = None
        try:
            self.run_phases()
            if self.stop_after is None:
                self.finish()
        except MissionFailed as e:
            failure = str(e)
            if isinstance(e, MissionStopped):
                if self.remote is not None:  # hold where it is: the running plan stops with the mission
                    try:
                        self.send("keypoints", bus.KeypointsCmd())
                    except (bus.CommandError, LockstepLost):
                        pass  # e-stopped, or the node is gone: nothing moves it on anyway
            elif not isinstance(e, LockstepLost):
                try:
                    self.wait(1.0)  # let the outcome show (e.g. the door swinging back)
                except MissionFailed:  # stopped meanwhile, or the node went: the report is made all the same
                    pass
        except bus.CommandError as e:
            failure = f"command refused: {e}"
        wall = time.perf_counter() - wall0
        if self.remote is not None:
            self.remote.settle()  # the node's last events
        if self.progress:
            sys.stderr.write("\n")
        report = metrics_from_states(self.states, self.door, self.release_t, self.core.fall_contacts, wall,
                                     self.core.door_contacts, self.core.frame_contacts)
        complete = failure is None and self.stop_after is None and self.standing_push is None
        report["success"] = bool(report["success"] and complete)
        report.update({
            "mission": "door", "failure": failure, "completed_phases": [p.name for p in self.phases if p.ok],
            "phases": [dataclasses.asdict(p) for p in self.phases],
            "grasp_log": [list(x) for x in self.core.grasp_log],
            "release_t": self.release_t,
            "door": dataclasses.asdict(self.door), "start": list(self.start),
            "plan": {"door_angle_deg": math.degrees(self.plan.door_angle), "handle_angle": self.plan.handle_angle,
                     "duration_s": self.plan.duration},
            "states": len(self.states), "missed_deadlines": self.core.missed_deadlines,
        })
        return report

    # ---- outputs -----------------------------------------------------------------------------------------
    def tracked(self) -> dict[str, np.ndarray]:
        """Measured base and gripper poses re-timed onto the plan's clock (per phase: plan start + time since the
        phase's last attempt started, clamped to the phase's planned duration), for Fig. 3, with the states'
        tracking errors (``base_error``, ``gripper_error``, m) at the same times."""
        last: dict[str, PhaseResult] = {}
        for p in self.phases:
            last[p.name] = p
        t_out, base, grip, base_err, grip_err = [], [], [], [], []
        order = sorted(last.values(), key=lambda p: p.t_start)
        for s in self.states:
            ph = None
            for p in order:
                if s.t >= p.t_start - 1e-9:
                    ph = p
            if ph is None:
                continue
            dur = self.plan.phase(ph.name).t_end - self.plan.phase(ph.name).t_start
            t_out.append(ph.plan_start + min(s.t - ph.t_start, dur))
            base.append(_matrix(s.base))
            grip.append(_matrix(s.gripper))
            base_err.append(s.base_error)
            grip_err.append(s.gripper_error)
        return {"t": np.array(t_out), "base": np.array(base).reshape(-1, 4, 4),
                "gripper": np.array(grip).reshape(-1, 4, 4), "base_error": np.array(base_err),
                "gripper_error": np.array(grip_err)}

    def plot(self, path: str) -> Path:
        """Fig. 3: the planned and the tracked base and gripper trajectories, and their tracking errors."""
        from planner.plot import plot_plan

        return plot_plan(self.plan, path, tracked=self.tracked())

    def write_snapshots(self) -> list[str]:
        """Render the phase-end states to PNGs in :attr:`snapshots` (a child process with an offscreen GL);
        RuntimeError with the renderer's message when it cannot render."""
        if not self.snapshots:
            return []
        return render_snapshots(self.door, self.start, self.snapshot_states, self.snapshots, robot=self.robot)


# ==============================================================================================================
# Snapshots (MuJoCo's offscreen renderer in a child process: MUJOCO_GL is read when mujoco is imported)
# ==============================================================================================================


def _gl_env(gl: str) -> dict[str, str]:
    return dict(os.environ, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl)


def _last_line(r: subprocess.CompletedProcess) -> str:
    return (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]


def gl_context_error(gl: str) -> str | None:
    """None when MuJoCo makes an offscreen GL context with ``MUJOCO_GL=gl``, else why not (the last line of
    the error). It runs in a child process: mujoco reads MUJOCO_GL when it is imported."""
    probe = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
    try:
        r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=_gl_env(gl),
                           timeout=120)
    except subprocess.TimeoutExpired:
        return "no GL context within 120 s"
    return None if r.returncode == 0 else _last_line(r)


def render_snapshots(door: models.DoorParams, start: tuple[float, float, float],
                     states: list[tuple[str, float, list[float]]], folder: str, width: int = 640,
                     height: int = 480, robot: models.RobotParams | None = None) -> list[str]:
    """PNG per (phase, t, full state) under ``folder``, rendered by a child process with MUJOCO_GL=egl, else
    osmesa (or the environment's MUJOCO_GL). Raises RuntimeError naming why: "cannot render" when no backend
    gives a GL context (missing libraries), "rendering ... failed" when one does and the render itself fails."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    job = {"door": dataclasses.asdict(door), "robot": dataclasses.asdict(robot or MISSION_ROBOT), "start": list(start), "states": states, "folder": str(folder),
           "width": width, "height": height}
    job_path = Path(folder) / ".snapshots.json"
    job_path.write_text(json.dumps(job))
    errors = []
    try:
        backends = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["egl", "osmesa"]
        for gl in backends:
            r = subprocess.run([sys.executable, "-m", "server.door_mission", "--render-job", str(job_path)],
                               capture_output=True, text=True, env=_gl_env(gl), timeout=600,
                               cwd=str(Path(__file__).resolve().parent.parent))
            if r.returncode == 0:
                return json.loads(r.stdout.strip().splitlines()[-1])
            why = gl_context_error(gl)  # only after a failure: a missing backend, or a render that broke?
            if why is None:
                raise RuntimeError(f"rendering snapshots failed with MUJOCO_GL={gl}, which gives a GL context: "
                                   f"{_last_line(r)}")
            errors.append(f"MUJOCO_GL={gl}: {why}")
    finally:
        job_path.unlink(missing_ok=True)
    raise RuntimeError("cannot render snapshots with MuJoCo's offscreen renderer (" + "; ".join(errors) +
                       "); install Debian's libegl1 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa)")


def _render_job(path: str) -> int:
    """Child process: render the job file of :func:`render_snapshots`; prints the list of files as JSON."""
    job = json.loads(Path(path).read_text())
    door = models.DoorParams(**job["door"])
    m = models.build_scene(door, models.RobotParams(**{k: tuple(v) if isinstance(v, list) else v
                                                      for k, v in job["robot"].items()}), start=tuple(job["start"]))
    d = mujoco.MjData(m)
    r = mujoco.Renderer(m, job["height"], job["width"])
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = [door.distance - 0.35, 0.0, 0.5]  # the robot side, seen from behind its right shoulder
    cam.distance, cam.azimuth, cam.elevation = 3.0, 35.0, -25.0
    out = []
    for i, (name, t, state) in enumerate(job["states"]):
        mujoco.mj_setState(m, d, np.asarray(state), mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        r.update_scene(d, camera=cam)
        img = r.render()
        f = Path(job["folder"]) / f"{i:02d}_{name}.png"
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.image

        matplotlib.image.imsave(f, img)
        out.append(str(f))
    r.close()
    print(json.dumps(out))
    return 0


# ==============================================================================================================
# Sweep
# ==============================================================================================================


def random_door(rng: np.random.Generator, base: models.DoorParams | None = None) -> tuple[models.DoorParams, dict]:
    """A door with parameters drawn uniformly over :data:`SWEEP_RANGES` (the handle spring's preload and
    stiffness scaled together), and the drawn values."""
    base = base or models.DoorParams()
    v = {k: float(rng.uniform(*r)) for k, r in SWEEP_RANGES.items()}
    s = v["handle_spring_scale"]
    door = dataclasses.replace(base, hinge_stiffness=v["hinge_stiffness"], hinge_preload=v["hinge_preload"],
                               hinge_damping=v["hinge_damping"], handle_preload=base.handle_preload * s,
                               handle_stiffness=base.handle_stiffness * s, handle_height=v["handle_height"],
                               width=v["width"], mass=v["mass"], unlatch_angle=v["unlatch_angle"])
    return door, v


def random_start(rng: np.random.Generator) -> tuple[float, float, float]:
    """Start pose (x, y, yaw) within +-0.1 m and +-10 deg of the origin."""
    return (float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-1, 1) * math.radians(10)))


def _sweep_one(job: tuple[int, dict, tuple[float, float, float]]) -> dict[str, Any]:
    i, door_kw, start = job
    door = models.DoorParams(**door_kw)
    try:
        rep = DoorMission(door, start).run()
    except Exception as e:  # one bad door must not end the sweep
        rep = {"success": False, "failure": f"{type(e).__name__}: {e}"}
    return {"i": i, "report": rep}


def run_sweep(n: int, seed: int, out_prefix: str | None = None, processes: int = 2, progress: bool = True,
              base: models.DoorParams | None = None) -> dict[str, Any]:
    """N random doors and start poses in ``processes`` processes; a table on stderr, CSV and PNG next to
    ``out_prefix`` (``{prefix}.csv``, ``{prefix}.png``). Returns the summary."""
    import multiprocessing as mp

    if n < 1:
        raise ValueError(f"--sweep needs N >= 1, got {n}")
    if int(processes) != processes or processes < 1:
        raise ValueError(f"a sweep needs at least 1 process, got {processes!r}")
    processes = min(int(processes), n)
    rng = np.random.default_rng(seed)
    jobs, drawn = [], []
    for i in range(n):
        door, v = random_door(rng, base)
        start = random_start(rng)
        v.update({"start_x": start[0], "start_y": start[1], "start_yaw_deg": math.degrees(start[2])})
        drawn.append(v)
        jobs.append((i, dataclasses.asdict(door), start))
    wall0 = time.perf_counter()
    results: list[dict | None] = [None] * n
    ctx = mp.get_context("spawn")
    with ctx.Pool(processes) as pool:
        for k, res in enumerate(pool.imap_unordered(_sweep_one, jobs)):
            results[res["i"]] = res["report"]
            if progress:
                done = int(30 * (k + 1) / n)
                ok = sum(1 for r in results if r and r.get("success"))
                sys.stderr.write(f"\rsweep [{'#' * done}{'.' * (30 - done)}] {k + 1}/{n} doors, {ok} succeeded, "
                                 f"{time.perf_counter() - wall0:6.0f} s")
                sys.stderr.flush()
    if progress:
        sys.stderr.write("\n")
    wall = time.perf_counter() - wall0
    rows = [sweep_row(v, r) for v, r in zip(drawn, results)]
    summary = {"n": n, "seed": seed, "succeeded": sum(r["success"] for r in rows),
               "success_rate": sum(r["success"] for r in rows) / n, "wall_s": wall, "rows": rows}
    cols = list(rows[0].keys())
    print_table(rows, cols)
    if out_prefix:
        Path(out_prefix).parent.mkdir(parents=True, exist_ok=True)
        with open(f"{out_prefix}.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
        plot_sweep(rows, f"{out_prefix}.png")
        summary["csv"], summary["png"] = f"{out_prefix}.csv", f"{out_prefix}.png"
    return summary


def sweep_row(drawn: dict[str, float], report: dict[str, Any] | None) -> dict[str, Any]:
    """One row of the sweep's table and CSV: the drawn parameters, then the outcome from the mission's report
    (``peak_arm_torque_pct``: the largest demanded arm torque in % of its limit; a door that did not run has
    zeros and no success)."""
    r = report or {}
    return {**{k: round(x, 4) for k, x in drawn.items()}, "success": bool(r.get("success")),
            "door_max_angle_deg": round(float(r.get("door_max_angle_deg", 0.0)), 2),
            "base_past_door_m": round(float(r.get("base_past_door_m", 0.0)), 3),
            "peak_gripper_force_n": round(float(r.get("peak_gripper_force_n", 0.0)), 1),
            "peak_arm_torque_pct": round(100.0 * float(r.get("peak_arm_torque_ratio", 0.0)), 1),
            "fell": bool(r.get("fell", False)), "first_contacts": first_contacts(r),
            "failure": r.get("failure") or "",
            "failed_criteria": " ".join(k for k, ok in (r.get("success_criteria") or {}).items() if not ok)}


def first_contacts(report: dict[str, Any]) -> str:
    """The first robot body, with its sim time, to touch each of the door frame, the door (a body other than a
    foot or the hand) and the floor (a fall), from a mission report: e.g. "frame RR_hip 13.44; floor FR_calf
    22.77" ("" when none did)."""
    out = []
    for what, key in (("frame", "frame_contacts"), ("door", "door_body_contacts"), ("floor", "fall_contacts")):
        seen = report.get(key) or {}
        if seen:
            body = min(seen, key=seen.get)
            out.append(f"{what} {body} {seen[body]:.2f}")
    return "; ".join(out)


def print_table(rows: list[dict], cols: list[str], stream: Any = None) -> None:
    """A fixed-width table of the sweep's rows (the free-text columns, failure and first contacts, last)."""
    stream = stream or sys.stderr
    text = [c for c in ("failure", "first_contacts") if c in cols]
    short = [c for c in cols if c not in text]
    stream.write(" ".join(f"{c[:11]:>11}" for c in short) + "  " + " | ".join(text) + "\n")
    for r in rows:
        stream.write(" ".join(f"{str(r[c])[:11]:>11}" for c in short) + "  " +
                     " | ".join(str(r[c])[:70] for c in text) + "\n")


def plot_sweep(rows: list[dict], path: str) -> None:
    """One panel per swept parameter: door angle reached against it, successes green, failures red."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    params = list(SWEEP_RANGES) + ["start_x", "start_y", "start_yaw_deg"]
    fig, axes = plt.subplots(3, 4, figsize=(14, 9), constrained_layout=True)
    for ax, p in zip(axes.ravel(), params):
        for ok, c in ((True, "tab:green"), (False, "tab:red")):
            xs = [r[p] for r in rows if r["success"] == ok]
            ys = [r["door_max_angle_deg"] for r in rows if r["success"] == ok]
            ax.scatter(xs, ys, c=c, s=18, label="success" if ok else "failure")
        ax.axhline(SUCCESS["door_deg"], color="0.5", ls=":")
        ax.set_xlabel(p)
        ax.set_ylabel("door max (deg)")
    axes.ravel()[-1].axis("off")
    axes.ravel()[0].legend(fontsize=7)
    ok = sum(r["success"] for r in rows)
    fig.suptitle(f"door sweep: {ok}/{len(rows)} succeeded")
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ==============================================================================================================
# quadmanip mission door
# ==============================================================================================================


@register("door")
def main(args: argparse.Namespace) -> int:
    """``quadmanip mission door [--door F.toml] [--report F.json] [--record F.mcap] [--plot F.png]
    [--snapshots DIR] [--sweep N --seed S [--jobs J]]``: 0 on success, 1 on failure, 2 when it cannot start."""
    on_bus = mission_mod._uses_bus(args)
    progress = not getattr(args, "no_progress", False)
    sweep, seed, jobs = getattr(args, "sweep", None), getattr(args, "seed", None), getattr(args, "jobs", None)
    try:
        if on_bus and sweep is not None:
            raise ValueError("--sweep runs its random doors on embedded simulations (two processes); it takes no "
                             "--connect, --listen or --zenoh-config")
        if on_bus and getattr(args, "door", None):
            raise ValueError("--door sets the door of an embedded sim; on the bus the sim node has its own door "
                             "(start it with `quadmanip sim --door FILE.toml`)")
        for opt in ("no_reset", "follow"):
            if getattr(args, opt, False) and not on_bus:
                raise ValueError(f"--{opt.replace('_', '-')} is for a mission on the bus (--connect, --listen or "
                                 "--zenoh-config)")
        door = models.DoorParams.from_toml(args.door) if getattr(args, "door", None) else models.DoorParams()
    except (ValueError, OSError) as e:
        print(f"quadmanip mission door: {e}", file=sys.stderr)
        return 2
    try:
        if sweep is not None:
            if jobs is not None and jobs < 1:
                raise ValueError(f"--jobs needs at least 1 process, got {jobs}")
            ignored = [f"--{opt}" for opt in ("record", "plot", "snapshots") if getattr(args, opt, None)]
            if ignored:
                raise ValueError(f"{', '.join(ignored)} cannot be used with --sweep (a sweep writes a table, a CSV "
                                 f"and a PNG of success against the parameters; run one door for these)")
            prefix = str(Path(args.report).with_suffix("")) if args.report else "door_sweep"
            mission_mod.check_distinct_paths({"--door": getattr(args, "door", None), "the sweep's CSV": f"{prefix}.csv",
                                              "the sweep's PNG": f"{prefix}.png", "--report": args.report})
            for path in (f"{prefix}.csv", f"{prefix}.png") + ((args.report,) if args.report else ()):
                mission_mod.prepare_output(path, "--report" if args.report else "the sweep's output")
        else:
            if seed is not None:
                raise ValueError("--seed is the random seed of --sweep; give --sweep N too")
            if jobs is not None:
                raise ValueError("--jobs is the number of processes of --sweep; give --sweep N too")
            mission_mod.check_distinct_paths({f"--{flag}": getattr(args, flag, None)
                                              for flag in ("door", "report", "record", "plot")})
            for flag in ("report", "record", "plot"):
                if getattr(args, flag, None):
                    mission_mod.prepare_output(getattr(args, flag), f"--{flag}")
            if getattr(args, "snapshots", None):
                mission_mod.prepare_output(args.snapshots, "--snapshots", folder=True)
    except ValueError as e:
        print(f"quadmanip mission door: {e}", file=sys.stderr)
        return 2
    if sweep is not None:
        try:
            summary = run_sweep(int(sweep), int(seed or 0), prefix, processes=2 if jobs is None else int(jobs),
                                progress=progress, base=door)
        except ValueError as e:
            print(f"quadmanip mission door: {e}", file=sys.stderr)
            return 2
        written = mission_mod.write_report(summary, args.report) if args.report else True
        print(json.dumps({k: v for k, v in summary.items() if k != "rows"}))
        return 0 if summary["succeeded"] == summary["n"] and written else 1
    if on_bus:
        from server.door_bus import run_on_bus

        return run_on_bus(args, progress, lambda mission, report: _outputs(mission, report, args, progress))
    try:
        mission = DoorMission(door, record=getattr(args, "record", None), snapshots=getattr(args, "snapshots", None),
                              progress=progress, robot_name=getattr(args, "robot", None))
    except ValueError as e:  # e.g. a door the planner cannot plan for (narrower than the robot)
        print(f"quadmanip mission door: cannot plan this door: {e}", file=sys.stderr)
        return 2
    return _outputs(mission, mission.run(), args, progress)


def _outputs(mission: DoorMission, report: dict[str, Any], args: argparse.Namespace, progress: bool) -> int:
    """After a run: the plot, the snapshots, the report file and the summary line; the exit status."""
    rc = 0 if report["success"] else 1
    if getattr(args, "plot", None):
        try:
            mission.plot(args.plot)
            report["plot"] = args.plot
        except (ValueError, OSError) as e:  # the mission's report is still written below
            print(f"quadmanip mission door: --plot: {e}", file=sys.stderr)
            report["plot_error"] = str(e)
            rc = 2 if rc == 0 else rc
    if getattr(args, "snapshots", None):
        try:
            report["snapshots"] = mission.write_snapshots()
        except (RuntimeError, OSError) as e:
            print(f"quadmanip mission door: --snapshots: {e}", file=sys.stderr)
            rc = 2 if rc == 0 else rc
            report["snapshots_error"] = str(e)
    if getattr(args, "report", None) and not mission_mod.write_report(report, args.report):
        rc = rc or 1
    keys = ("success", "failure", "door_max_angle_deg", "base_past_door_m", "duration_s", "wall_s", "realtime_factor")
    print(json.dumps({k: report[k] for k in keys}))
    if progress:
        print(f"door mission {'succeeded' if report['success'] else 'FAILED'}: {report['failure'] or 'all phases'}",
              file=sys.stderr)
    return rc


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--render-job":
        raise SystemExit(_render_job(sys.argv[2]))
    from server.cli import main as cli_main

    raise SystemExit(cli_main(["mission", "door", *sys.argv[1:]]))
