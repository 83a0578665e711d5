"""The spring-loaded door: spring and damping torques, the switched latch, geometry, and DoorParams refusals.

Physics expectations are written from DESIGN.md's figures: spring torque = -(preload + stiffness * angle),
damping torque = -damping * rate, the latch holds the leaf under a 50 N push at the handle until the handle is past
``unlatch_angle``, and catches again once the leaf is back at the frame with the handle up.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

import models
from models import DoorParams

PUSH_N = 50.0


@pytest.fixture(scope="module")
def scene() -> mujoco.MjModel:
    return models.build_scene()


def dofs(m: mujoco.MjModel) -> tuple[int, int, int, int]:
    """(qpos adr, dof adr) of door_hinge, then of door_handle."""
    h, g = m.joint("door_hinge").id, m.joint("door_handle").id
    return int(m.jnt_qposadr[h]), int(m.jnt_dofadr[h]), int(m.jnt_qposadr[g]), int(m.jnt_dofadr[g])


def push_at_handle(m: mujoco.MjModel, d: mujoco.MjData, door: DoorParams, force: float) -> None:
    """Apply ``force`` N along world +x to the leaf at the handle pivot, as a wrench about the leaf's COM
    (xfrc_applied acts at the COM: torque = (p - com) x F)."""
    geo = models.door_geometry(door)
    leaf = m.body("door_leaf").id
    point = d.xpos[leaf] + d.xmat[leaf].reshape(3, 3) @ (geo.handle_pivot - geo.hinge_point)
    f = np.array([force, 0.0, 0.0])
    d.xfrc_applied[leaf, :3] = f
    d.xfrc_applied[leaf, 3:] = np.cross(point - d.xipos[leaf], f)


def run(m: mujoco.MjModel, d: mujoco.MjData, seconds: float, door: DoorParams, push: float = 0.0,
        handle_torque: float = 0.0) -> tuple[float, float]:
    """Step the world with models.sim_step under a push and a handle torque; return the max door and handle
    angles reached."""
    _, _, _, gv = dofs(m)
    max_door = max_handle = -math.inf
    for _ in range(int(round(seconds / m.opt.timestep))):
        push_at_handle(m, d, door, push)
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[gv] = handle_torque
        models.sim_step(m, d)
        a, h = models.door_angles(m, d)
        max_door, max_handle = max(max_door, a), max(max_handle, h)
    d.xfrc_applied[:] = 0.0
    d.qfrc_applied[:] = 0.0
    return max_door, max_handle


def check_springs(m: mujoco.MjModel, door: DoorParams) -> None:
    d = mujoco.MjData(m)
    hq, hv, gq, gv = dofs(m)
    for angle in (0.0, 0.2, 0.7, 1.5):
        for handle in (0.0, 0.3, 0.9):
            d.qpos[hq], d.qpos[gq] = angle, handle
            d.qvel[:] = 0.0
            mujoco.mj_forward(m, d)
            assert d.qfrc_passive[hv] == pytest.approx(-(door.hinge_preload + door.hinge_stiffness * angle), abs=1e-12)
            assert d.qfrc_passive[gv] == pytest.approx(-(door.handle_preload + door.handle_stiffness * handle),
                                                       abs=1e-12)
    # damping at a rate
    d.qpos[hq], d.qpos[gq] = 0.4, 0.2
    d.qvel[hv], d.qvel[gv] = 0.8, -1.5
    mujoco.mj_forward(m, d)
    assert d.qfrc_passive[hv] == pytest.approx(
        -(door.hinge_preload + door.hinge_stiffness * 0.4) - door.hinge_damping * 0.8, abs=1e-12)
    assert d.qfrc_passive[gv] == pytest.approx(
        -(door.handle_preload + door.handle_stiffness * 0.2) - door.handle_damping * -1.5, abs=1e-12)


def test_spring_and_damping_torques(scene: mujoco.MjModel) -> None:
    check_springs(scene, DoorParams())


def test_spring_torques_of_a_custom_door() -> None:
    door = DoorParams(hinge_preload=5.0, hinge_stiffness=12.0, hinge_damping=3.5, handle_preload=0.5,
                      handle_stiffness=2.0, handle_damping=0.1)
    check_springs(models.build_scene(door), door)


def test_joint_stops_and_axes(scene: mujoco.MjModel) -> None:
    """Hinge: axis +z through the hinge point, range [0, hinge_max]; handle: its own stop at handle_max."""
    door = DoorParams()
    geo = models.door_geometry(door)
    d = mujoco.MjData(scene)
    models.reset_to_stand(scene, d)
    h, g = scene.joint("door_hinge").id, scene.joint("door_handle").id
    np.testing.assert_allclose(scene.jnt_range[h], [0.0, door.hinge_max])
    np.testing.assert_allclose(scene.jnt_range[g], [0.0, door.handle_max])
    assert scene.jnt_limited[h] and scene.jnt_limited[g]
    np.testing.assert_allclose(d.xaxis[h], geo.hinge_axis, atol=1e-12)
    np.testing.assert_allclose(d.xanchor[h], geo.hinge_point, atol=1e-12)
    np.testing.assert_allclose(d.xaxis[g], geo.handle_axis, atol=1e-12)
    np.testing.assert_allclose(d.xanchor[g], geo.handle_pivot, atol=1e-12)
    assert scene.body("door_leaf").mass[0] == pytest.approx(door.mass)


def test_geometry_matches_the_simulated_handle(scene: mujoco.MjModel) -> None:
    """door_geometry().handle_point (what the planner uses) is where MuJoCo puts the lever, at any angles;
    positive door angles move the free edge away from the robot (+x), positive handle angles turn it down."""
    door = DoorParams()
    geo = models.door_geometry(door)
    d = mujoco.MjData(scene)
    hq, _, gq, _ = dofs(scene)
    site = scene.site("handle_grasp").id
    along = scene.site_pos[site][1]
    for a, h in ((0.0, 0.0), (0.5, 0.0), (0.3, 0.8), (1.2, 0.4)):
        d.qpos[hq], d.qpos[gq] = a, h
        mujoco.mj_kinematics(scene, d)
        np.testing.assert_allclose(d.site_xpos[site], geo.handle_point(a, h, along), atol=1e-12)
        tip = geo.handle_point(a, h, door.handle_length)
        pivot = geo.handle_point(a, h, 0.0)
        if h > 0:
            assert tip[2] < pivot[2]  # turned down
    d.qpos[hq], d.qpos[gq] = 0.5, 0.0
    mujoco.mj_kinematics(scene, d)
    leaf_geom = scene.geom("door_leaf").id
    assert d.geom_xpos[leaf_geom][0] > door.distance + 0.1  # opened away from the robot
    # closed: the leaf's robot-side face is the plane x = distance - thickness/2
    d.qpos[hq] = 0.0
    mujoco.mj_kinematics(scene, d)
    face = d.geom_xpos[leaf_geom][0] - scene.geom_size[leaf_geom][0]
    assert face == pytest.approx(door.distance - door.thickness / 2, abs=1e-12)


def test_handle_rests_up_without_help(scene: mujoco.MjModel) -> None:
    """The handle spring's preload beats the lever's weight: left alone the handle stays up, latch engaged."""
    door = DoorParams()
    d = mujoco.MjData(scene)
    models.reset_to_stand(scene, d)
    max_door, max_handle = run(scene, d, 0.3, door)
    assert max_handle < 0.01 and max_door < 1e-3
    assert models.latch_engaged(scene, d)


def test_latch_holds_push_opens_after_unlatch_closes_and_relatches(scene: mujoco.MjModel) -> None:
    door = DoorParams()
    d = mujoco.MjData(scene)
    models.reset_to_stand(scene, d)
    assert models.latch_engaged(scene, d)

    # 1. handle up, 50 N push at the handle: the latch holds
    max_door, _ = run(scene, d, 0.5, door, push=PUSH_N)
    assert max_door < 2e-3, max_door
    assert models.latch_engaged(scene, d)

    # 2. handle turned part-way (below unlatch_angle): still latched
    max_door, max_handle = run(scene, d, 0.5, door, push=PUSH_N, handle_torque=0.6)
    assert 0.15 < max_handle < door.unlatch_angle, max_handle
    assert max_door < 2e-3
    assert models.latch_engaged(scene, d)

    # 3. handle held past unlatch_angle (against its stop): the latch releases and the push opens the door
    max_door, max_handle = run(scene, d, 0.6, door, push=PUSH_N, handle_torque=1.5)
    assert max_handle > door.unlatch_angle
    assert not models.latch_engaged(scene, d)
    assert max_door > 0.3, max_door
    assert models.door_angles(scene, d)[0] <= door.hinge_max + 0.02

    # 4. let go of everything: the spring swings it shut, the handle springs up, the latch catches again
    hq, hv, gq, _ = dofs(scene)
    closed_at = None
    for i in range(4000):
        models.sim_step(scene, d)
        if closed_at is None and models.latch_engaged(scene, d):
            closed_at = i
    assert closed_at is not None, models.door_angles(scene, d)
    a, h = models.door_angles(scene, d)
    assert abs(a) < door.relatch_angle and abs(h) < 0.01
    assert abs(d.qvel[hv]) < 1e-3
    assert models.latch_engaged(scene, d)

    # 5. and it holds again
    max_door, _ = run(scene, d, 0.5, door, push=PUSH_N)
    assert max_door < 2e-3
    assert models.latch_engaged(scene, d)


def test_door_without_latch_opens_under_the_push(scene: mujoco.MjModel) -> None:
    """Control for the latch test: with the latch forced off (handle up) the same push opens the door,
    and the latch re-engages only once the leaf is back."""
    door = DoorParams()
    d = mujoco.MjData(scene)
    models.reset_to_stand(scene, d)
    hq, _, _, _ = dofs(scene)
    d.qpos[hq] = 0.2  # open, handle up: update_latch must not catch while the leaf is away from the frame
    d.eq_active[scene.equality("door_latch").id] = 0
    models.update_latch(scene, d)
    assert not models.latch_engaged(scene, d)
    max_door, _ = run(scene, d, 0.3, door, push=PUSH_N)
    assert max_door > 0.3


@pytest.mark.parametrize("looked_up", [False, True])
def test_update_latch_thresholds(scene: mujoco.MjModel, looked_up: bool) -> None:
    """update_latch's switching rule at and around its thresholds, read from the model (by name, or from the
    DoorIndex looked up once, as the simulation does every physics step) or from a DoorParams."""
    door = DoorParams()
    d = mujoco.MjData(scene)
    hq, _, gq, _ = dofs(scene)
    eq = scene.equality("door_latch").id
    index = models.DoorIndex.of(scene) if looked_up else None

    def after(active: int, door_angle: float, handle: float, params: DoorParams | None = None) -> bool:
        d.eq_active[eq] = active
        d.qpos[hq], d.qpos[gq] = door_angle, handle
        models.update_latch(scene, d, params, index=index)
        assert models.door_angles(scene, d, index) == (door_angle, handle)
        return models.latch_engaged(scene, d)

    u, r = door.unlatch_angle, door.relatch_angle
    assert after(1, 0.0, u - 1e-6) is True
    assert after(1, 0.0, u + 1e-6) is False
    assert after(0, r / 2, u + 0.05) is False  # back at the frame but handle still down
    assert after(0, r * 2, 0.0) is False  # handle up but leaf still open
    assert after(0, r / 2, 0.0) is True
    # explicit params override the model's numbers
    other = DoorParams(unlatch_angle=0.3)
    assert after(1, 0.0, 0.4, other) is False
    assert after(1, 0.0, 0.4) is True


def test_door_index_is_what_the_names_give() -> None:
    """DoorIndex.of reads the latch thresholds of the door the scene was built with, and the same ids and qpos
    addresses as the name lookups."""
    door = DoorParams(unlatch_angle=0.52, relatch_angle=0.03)
    m = models.build_scene(door)
    ix = models.DoorIndex.of(m)
    assert (ix.unlatch, ix.relatch) == (0.52, 0.03)
    assert ix.latch == m.equality("door_latch").id and ix.weld == m.equality(models.GRASP_WELD).id
    assert ix.hinge_qpos == m.jnt_qposadr[m.joint("door_hinge").id]
    assert ix.handle_qpos == m.jnt_qposadr[m.joint("door_handle").id]


# ---- DoorParams ---------------------------------------------------------------------------------------

def test_defaults_are_the_design_figures() -> None:
    d = DoorParams()
    assert (d.width, d.height, d.mass) == (0.9, 2.0, 25.0)
    assert (d.hinge_preload, d.hinge_stiffness, d.hinge_damping) == (3.0, 8.0, 2.0)
    assert (d.handle_length, d.handle_height, d.handle_inset) == (0.12, 0.90, 0.07)
    assert (d.handle_preload, d.handle_stiffness, d.handle_max, d.unlatch_angle) == (0.3, 1.2, 1.0, 0.6)
    assert d.distance == 1.0


@pytest.mark.parametrize("kwargs, field", [
    ({"mass": -1.0}, "mass"),
    ({"mass": 0.0}, "mass"),
    ({"width": -0.9}, "width"),
    ({"hinge_stiffness": -8.0}, "hinge_stiffness"),
    ({"handle_damping": -0.1}, "handle_damping"),
    ({"handle_height": 2.5}, "handle_height"),
    ({"handle_height": 2.0}, "handle_height"),
    ({"unlatch_angle": 1.2}, "unlatch_angle"),
    ({"unlatch_angle": 1.0}, "unlatch_angle"),
    ({"width": float("nan")}, "width"),
    ({"hinge_preload": float("nan")}, "hinge_preload"),
    ({"mass": float("inf")}, "mass"),
    ({"mass": "heavy"}, "mass"),
    ({"handle_length": None}, "handle_length"),
    ({"distance": True}, "distance"),
    ({"hinge_max": 4.0}, "hinge_max"),
    ({"width": 0.5, "handle_inset": 0.3, "handle_length": 0.25}, "handle_inset"),
    ({"hinge_stiffness": 0.0}, "hinge_preload needs hinge_stiffness"),
    ({"handle_stiffness": 0.0}, "handle_preload needs handle_stiffness"),
    ({"relatch_angle": 1.0}, "relatch_angle"),
])
def test_invalid_door_params_raise_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        DoorParams(**kwargs)


def test_valid_edge_values_are_accepted() -> None:
    DoorParams(hinge_preload=0.0, hinge_stiffness=0.0, hinge_damping=0.0, handle_inset=0.0)
    DoorParams(handle_preload=0.0, handle_stiffness=0.0, relatch_angle=0.1)
    DoorParams(mass=40, width=0.8)  # ints are numbers too


def _toml(values: dict, table: bool) -> str:
    lines = ["[door]"] if table else []
    lines += [f"{k} = {v!r}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("table", [False, True])
def test_from_toml_round_trip(tmp_path: Path, table: bool) -> None:
    door = DoorParams(width=0.8, mass=40.0, hinge_preload=4.5, hinge_stiffness=10.25, handle_height=1.0,
                      unlatch_angle=0.55, relatch_angle=0.02)
    path = tmp_path / "door.toml"
    path.write_text(_toml(dataclasses.asdict(door), table))
    assert DoorParams.from_toml(str(path)) == door
    # a partial file keeps the defaults for the rest
    path.write_text(_toml({"mass": 30.0}, table))
    assert DoorParams.from_toml(str(path)) == DoorParams(mass=30.0)


def test_from_toml_refuses_unknown_and_bad_fields(tmp_path: Path) -> None:
    path = tmp_path / "door.toml"
    path.write_text("width = 0.8\nspring_force = 3.0\n")
    with pytest.raises(ValueError, match="spring_force"):
        DoorParams.from_toml(str(path))
    path.write_text("[door]\nmass = -5.0\n")
    with pytest.raises(ValueError, match="mass"):
        DoorParams.from_toml(str(path))
    path.write_text('mass = "heavy"\n')
    with pytest.raises(ValueError, match="mass"):
        DoorParams.from_toml(str(path))
    path.write_text("mass = = 3\n")
    with pytest.raises(ValueError):
        DoorParams.from_toml(str(path))
    path.write_text("width = 0.8\n[door]\nmass = 20.0\n")  # keys beside the table would be dropped
    with pytest.raises(ValueError, match=r"not both \(found width beside \[door\]\)"):
        DoorParams.from_toml(str(path))
    path.write_text(f"width = 1{'0' * 400}\n")  # an integer beyond float range, as TOML allows
    with pytest.raises(ValueError, match="width must be finite"):
        DoorParams.from_toml(str(path))


@pytest.mark.parametrize("name", sorted(models.door.DOOR_RANGES))
def test_every_field_is_refused_outside_the_range_the_world_is_built_for(name: str) -> None:
    """Just outside either end of DOOR_RANGES (and at 1e300, which overflowed the planner or turned the
    simulation to NaN before) the door is refused, naming the field; the ends themselves are accepted where
    the other checks allow."""
    lo, hi, unit = models.door.DOOR_RANGES[name]
    for bad in (hi * 1.01 + 1e-9, 1e300) + ((lo * 0.99 - 1e-9,) if lo > 0 else ()):
        with pytest.raises(ValueError, match=rf"DoorParams\.{name} = .* is outside .* {unit}"):
            DoorParams(**{name: bad})
    default = getattr(DoorParams(), name)
    assert lo <= default <= hi  # DESIGN's defaults lie inside


def test_leaf_inertia_is_a_plate_of_its_thickness_width_and_height() -> None:
    """The leaf's explicit inertia equals what MuJoCo infers for a solid box of the leaf's size and mass."""
    door = DoorParams(width=0.85, height=2.1, thickness=0.05, mass=30.0)
    m = models.build_scene(door=door)
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="plate")
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[door.thickness / 2, door.width / 2, door.height / 2],
                  mass=door.mass)
    box = spec.compile()
    np.testing.assert_allclose(m.body_inertia[m.body("door_leaf").id], box.body_inertia[box.body("plate").id],
                               rtol=1e-9)
