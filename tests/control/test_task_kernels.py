"""Tests of control._task_kernels, the compiled twin of the task rows, against the numpy reference of each task.

The kernels do the reference's arithmetic operation for operation, so the rows must be equal bit for bit
(compared as bytes: -0.0 and 0.0 differ there), not merely close."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

import models
from control import _task_kernels as kernels  # no skip: an install that did not build them must fail here
from control.description import Workspace
from control.tasks import (FloatingBaseDynamics, ForceRegularization, FramePose, FrictionCone, JointLimits, Posture,
                           StanceContact, SwingFoot, TorqueLimits, actuated_rows, pose_error)
from control.tasks.base import NATIVE_AVAILABLE, TaskRows, native
from control.wbc import WbcConfig, WholeBodyController, stack_rows
from planner import Trajectory

from .tasks.helpers import random_state


def same_bits(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Equal shape, dtype and bytes (None equal to None)."""
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and a.dtype == b.dtype and np.ascontiguousarray(a).tobytes() == \
        np.ascontiguousarray(b).tobytes()


def assert_same_rows(native_rows: TaskRows, reference_rows: TaskRows) -> None:
    for part in "AbCd":
        got, want = getattr(native_rows, part), getattr(reference_rows, part)
        assert same_bits(got, want), f"{part}: largest difference " \
            f"{np.max(np.abs(got - want)) if got is not None and want is not None else 'one is None'}"


def workspaces(robot, native_flag: bool):
    """Workspaces at random states with every kind of stance (all feet, a diagonal pair, one foot, none)."""
    for seed in range(6):
        q, v = random_state(robot, seed)
        for stance in ([True] * 4, [True, False, False, True], [False, True, True, True], [False] * 4):
            ws = Workspace.create(robot)
            ws.native = native_flag
            ws.update(q, v, np.array(stance), 0.002 * seed)
            yield ws


def both(robot, compute) -> None:
    """``compute(ws)`` on a native and on a reference workspace at the same states: the same rows."""
    for ws_n, ws_r in zip(workspaces(robot, True), workspaces(robot, False)):
        assert native(ws_n) is kernels and native(ws_r) is None
        assert_same_rows(compute(ws_n), compute(ws_r))


def test_kernels_are_built_and_used_by_default() -> None:
    assert NATIVE_AVAILABLE, "control/_task_kernels.pyx is not built: run `pip install -e .`"
    c = WholeBodyController()
    assert c.ws.native and c.solver.native
    r = WholeBodyController(config=WbcConfig(native=False))
    assert not r.ws.native and not r.solver.native


@pytest.mark.parametrize("task", [FloatingBaseDynamics(), TorqueLimits(), TorqueLimits(margin=0.7), StanceContact(),
                                  StanceContact(kd=4.0), FrictionCone(), FrictionCone(mu=0.3, f_min=0.0, f_max=90.0),
                                  JointLimits(), JointLimits(horizon=0.2, velocity_horizon=0.001, margin=0.3)],
                         ids=lambda t: type(t).__name__)
def test_rows_of_the_physics_tasks_are_the_references(robot, task) -> None:
    both(robot, task.compute)


def test_eq5_map_is_the_references(robot) -> None:
    for ws_n, ws_r in zip(workspaces(robot, True), workspaces(robot, False)):
        for got, want in zip(actuated_rows(ws_n), actuated_rows(ws_r)):
            assert same_bits(got, want)


def test_joint_limits_past_a_limit_are_the_references(robot) -> None:
    """Joints beyond their ranges and faster than their limits: the crossed bounds' midpoint, as the reference."""
    task = JointLimits()
    for native_flag in (True, False):
        ws = Workspace.create(robot)
        ws.native = native_flag
        q, v = random_state(robot, 7)
        q[7:] = np.where(np.arange(robot.nu) % 2, robot.q_upper + 0.2, robot.q_lower - 0.2)
        v[6:] = np.where(np.arange(robot.nu) % 3, 3.0, -3.0) * robot.speed
        ws.update(q, v, np.ones(4, dtype=bool))
        if native_flag:
            got = task.compute(ws)
        else:
            want = task.compute(ws)
    assert_same_rows(got, want)
    lower, upper = task.bounds(ws)
    assert (lower == upper).any()  # some bounds did cross


@pytest.mark.parametrize("load", [[1.0, 1.0, 1.0, 1.0], [0.0, 0.3, 1.0, 0.7], [-0.5, 1.5, 0.999, 0.0],
                                  [0.0, 0.0, 0.0, 0.0], [1e-12, 0.0, 0.0, 0.0], (0.2, 0.4, 0.6, 0.8)])
def test_load_shared_rows_are_the_references(robot, load) -> None:
    """The friction cone's capped normal forces and the force regularisation's shares, for loads below, at and
    beyond [0, 1], none at all (the even share), and a tuple rather than an array."""
    both(robot, FrictionCone(load=load).compute)
    both(robot, ForceRegularization(load=load).compute)


def test_swing_foot_rows_are_the_references(robot) -> None:
    rng = np.random.default_rng(5)
    for ws_n, ws_r in zip(workspaces(robot, True), workspaces(robot, False)):
        targets = [ws_n.foot_positions + rng.normal(0, 0.05, (4, 3)), rng.normal(0, 0.5, (4, 3)),
                   rng.normal(0, 5.0, (4, 3))]
        task_n, task_r = SwingFoot(kp=250.0, kd=30.0), SwingFoot(kp=250.0, kd=30.0)
        task_n.set_targets(*targets)
        task_r.set_targets(*targets)
        assert_same_rows(task_n.compute(ws_n), task_r.compute(ws_r))
        # the error norm, a diagnostic, sums its squares in order where numpy's dot may not: equal to rounding
        np.testing.assert_allclose(task_n.last_error, task_r.last_error, rtol=1e-15, atol=0.0)
        assert (task_n.last_error[ws_n.stance] == 0.0).all()


def test_posture_rows_are_the_references(robot) -> None:
    rng = np.random.default_rng(6)
    dofs = (6, 9, 12, 19, 20, 24)
    task = Posture(dofs, rng.uniform(-1, 1, len(dofs)), kp=33.0, kd=7.0)
    both(robot, task.compute)
    full = Posture(tuple(range(6, robot.nv)), rng.uniform(-1, 1, robot.nu))
    both(robot, full.compute)


@pytest.mark.parametrize("directions", [(0, 1, 2, 3, 4, 5), (2, 3, 4, 5), (0, 1), (3, 4, 5), (5, 0, 3)])
def test_frame_pose_rows_and_integral_are_the_references(robot, directions) -> None:
    """Several ticks of a frame task with an integral gain that reaches its clamp: the same rows, errors and
    integral in both, tick after tick (the integral is the task's state)."""
    rng = np.random.default_rng(sum(directions))
    ki = (4000.0, 2000.0)
    tasks = {flag: FramePose(robot.gripper_frame, kp=(900.0, 300.0), kd=(60.0, 35.0), ki=ki, directions=directions,
                             integral_limit=2.0) for flag in (True, False)}
    offset, turn = rng.normal(0, 0.2, 3), pin.exp3(rng.normal(0, 0.3, 3))  # the same error each tick: it winds up
    for tick, (ws_n, ws_r) in enumerate(zip(workspaces(robot, True), workspaces(robot, False))):
        X = ws_n.frame_pose(robot.gripper_frame).copy()
        X[:3, 3] += offset
        X[:3, :3] = X[:3, :3] @ turn
        twist, accel = rng.normal(0, 0.3, 6), rng.normal(0, 2.0, 6)
        rows = {}
        for flag, ws in ((True, ws_n), (False, ws_r)):
            tasks[flag].set_target(X, twist, accel)
            rows[flag] = tasks[flag].compute(ws)
        assert_same_rows(rows[True], rows[False])
        assert same_bits(tasks[True].last_error, tasks[False].last_error)
        assert same_bits(tasks[True].integral, tasks[False].integral), tick
    assert np.abs(tasks[True].integral * np.repeat(ki, 3)).max() == pytest.approx(2.0)  # the clamp was reached


def test_stack_refuses_rows_that_do_not_fit() -> None:
    A, b = np.ones((2, 5)), np.ones(2)
    with pytest.raises(ValueError, match="columns"):
        kernels.stack([TaskRows(A=A, b=b), TaskRows(A=np.ones((1, 4)), b=np.ones(1))], [1.0, 1.0])
    with pytest.raises(ValueError, match="right-hand side"):
        kernels.stack([TaskRows(A=A, b=np.ones(3))], [1.0])
    with pytest.raises(TypeError):
        kernels.stack([TaskRows(C=np.ones((2, 5), dtype=int), d=np.ones(2))], [1.0])
    A2, b2, C2, d2 = kernels.stack([TaskRows(A=A, b=b), TaskRows(C=2 * A, d=b), TaskRows()], [3.0, 1.0, 1.0])
    assert same_bits(A2, 3.0 * A) and same_bits(b2, 3.0 * b) and same_bits(C2, 2 * A) and same_bits(d2, b)
    assert kernels.stack([TaskRows()], [1.0]) == (None, None, None, None)


def test_stack_is_the_numpy_reference() -> None:
    rng = np.random.default_rng(9)
    for _ in range(50):
        rows, scales = [], []
        for _ in range(int(rng.integers(1, 5))):
            m, k = (int(v) for v in rng.integers(0, 7, 2))
            A = rng.normal(size=(m, 9)) if rng.random() < 0.7 else None
            C = np.asfortranarray(rng.normal(size=(k, 9))) if rng.random() < 0.5 else None
            rows.append(TaskRows(A=A, b=None if A is None else rng.normal(size=m),
                                 C=C, d=None if C is None else rng.normal(size=k)[::-1]))
            scales.append(1.0 if rng.random() < 0.5 else float(rng.uniform(0.01, 4.0)))
        for got, want in zip(kernels.stack(rows, scales), stack_rows(rows, scales)):
            assert same_bits(got, want)


def test_levels_with_rows_of_other_dtypes_go_through_numpy() -> None:
    """A task of the caller's whose rows are integer arrays: the kernel's stack refuses them and the level is
    numpy's concatenation, converted by Level.stacked, as without the kernels."""
    c = WholeBodyController()
    c.compute(0.0, *_standing())

    class IntegerPosture(Posture):
        def compute(self, ws):
            rows = super().compute(ws)
            return TaskRows(A=rows.A.astype(int), b=np.round(rows.b).astype(int))

    c.tasks["fingers"] = IntegerPosture(c.robot.finger_dofs, np.zeros(2), name="fingers")
    levels = c.levels()
    motion = levels[2]
    assert motion.A.dtype == np.float64 and motion.A.shape == (4 + 3 + 12 + 2, c.robot.nx)
    assert (motion.A[-2:, list(c.robot.finger_dofs)] == np.eye(2)).all()


def _standing() -> tuple[np.ndarray, np.ndarray]:
    m = models.build_scene()
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    return d.qpos.copy(), d.qvel.copy()


def test_controller_levels_are_the_references_in_closed_loop() -> None:
    """A walking step forward with the gripper reaching out (its integral on): the native controller closes
    the loop in MuJoCo; a reference controller (WbcConfig(native=False), also the Python HQP) gets the same
    states. Every level of every tick is the same bit for bit, and the torques agree to the HQP's rounding."""
    m = models.build_scene()
    d = mujoco.MjData(m)
    models.reset_to_stand(m, d)
    mujoco.mj_forward(m, d)
    ctrl = {True: WholeBodyController(), False: WholeBodyController(config=WbcConfig(native=False))}
    captured: dict[bool, list] = {True: [], False: []}
    for flag, c in ctrl.items():
        c.reset(d.qpos, d.qvel)
        X0 = c.base_hold
        X1 = X0.copy()
        X1[0, 3] += 0.25
        G0 = c.gripper_target(0.0)[0]
        G1 = G0.copy()
        G1[:3, 3] += [0.1, 0.05, -0.05]
        c.set_targets(base=Trajectory.from_keypoints([0.0, 1.2], [X0, X1]),
                      gripper=Trajectory.from_keypoints([0.0, 0.8], [G0, G1]), gripper_in_base=False)
        levels = c.levels
        c.levels = lambda levels=levels, out=captured[flag]: out.append(levels()) or out[-1]
    ticks = walked = 0
    worst = 0.0
    for k in range(1400):
        if k == 1100:  # the last 0.3 s with the arm stowed: the gripper's level takes the arm's posture
            for c in ctrl.values():
                c.stow_arm()
        if k % 2 == 0:
            contact = models.foot_contact_forces(m, d) > 1.0
            tau = {flag: c.compute(d.time, d.qpos, d.qvel, foot_contact=contact)[0] for flag, c in ctrl.items()}
            for lv_n, lv_r in zip(captured[True][-1], captured[False][-1]):
                assert lv_n.name == lv_r.name
                for part in "AbCd":
                    assert same_bits(getattr(lv_n, part), getattr(lv_r, part)), (d.time, lv_n.name, part)
            worst = max(worst, float(np.max(np.abs(tau[True] - tau[False]))))
            walked += not ctrl[True].stance.all()
            ticks += 1
        d.ctrl[:] = tau[True]
        models.sim_step(m, d)
    assert ticks == 700 and walked > 50  # the feet did step
    assert captured[True][-1][2].A.shape[0] == 4 + 5 + 12 + 2  # the stowed arm's five joints in the gripper's place
    assert d.qpos[2] > 0.3 and d.qpos[0] > 0.15  # upright, and it went forward
    assert worst < 1e-9  # N m (6.6e-13 measured)


def test_pose_error_bit_for_bit_and_the_reference_is_the_se3_log() -> None:
    """The frame tasks' error [p_d - p; R log3(R^T R_d)]: the kernel's bits are the reference's, and the
    reference is Pinocchio's log6 of X^-1 X_des turned into the world, to rounding."""
    for seed in range(300):
        rng = np.random.default_rng(seed)
        X, Xd = np.eye(4), np.eye(4)
        X[:3, :3], Xd[:3, :3] = pin.exp3(rng.normal(size=3)), pin.exp3(rng.normal(scale=0.3 if seed % 2 else 2.0, size=3))
        X[:3, 3], Xd[:3, 3] = rng.normal(size=3), rng.normal(size=3)
        if seed % 7 == 0:
            Xd = X.copy()  # no error: zeros
        want = pose_error(X, Xd)
        assert same_bits(kernels.pose_error(X, Xd), want)
        assert same_bits(kernels.pose_error(X.T.copy().T, Xd[:, :]), want)  # strided (Fortran-order) input too
        log = pin.log6(pin.SE3(X).actInv(pin.SE3(Xd)))
        np.testing.assert_allclose(want, np.r_[Xd[:3, 3] - X[:3, 3], X[:3, :3] @ log.angular], atol=1e-13)
    for fn in (pose_error, kernels.pose_error):  # a 3x3 rotation is not a pose: refused, not read past its end
        with pytest.raises(ValueError, match="two 4x4 poses"):
            fn(np.eye(3), np.eye(3))


def test_frame_integral_step_bit_for_bit_with_clamping_and_nan() -> None:
    """The gripper's integral step: the same term and kept integral as numpy's, clamped entries, entries whose
    gain is off, and a NaN error (kept as NaN, as np.maximum and np.minimum keep it)."""
    rng = np.random.default_rng(11)
    ki = np.repeat([4000.0, 0.0], 3)
    on = ki > 0
    ki_div = np.where(on, ki, 1.0)
    for k in range(200):
        integral = rng.normal(scale=0.02, size=6)
        e = rng.normal(scale=0.05, size=6)
        if k % 10 == 0:
            e[k % 6] = np.nan
        dt, lim = float(rng.uniform(0.0, 0.01)), 60.0
        ref_integral = integral.copy()
        ref_integral += e * dt
        term = np.minimum(np.maximum(ki * ref_integral, -lim), lim)
        kept = np.where(on, term / ki_div, 0.0)
        got_term, got_kept = kernels.frame_integral(integral, e, dt, ki, lim, on, ki_div)
        assert same_bits(got_term, term) and same_bits(got_kept, kept) and same_bits(integral, ref_integral)
    big = np.full(6, 1.0)  # K_i integral = 4000: clamped to the limit
    t, _ = kernels.frame_integral(big, np.zeros(6), 0.0, ki, 60.0, on, ki_div)
    assert t[:3].tolist() == [60.0] * 3 and t[3:].tolist() == [0.0] * 3
    frozen = np.zeros(6)
    frozen.flags.writeable = False
    with pytest.raises(TypeError, match="read-only"):
        kernels.frame_integral(frozen, np.zeros(6), 0.0, ki, 60.0, on, ki_div)
