"""The robot and the world: published figures, the MJCF built in code, the door."""

from models.arrays import all_finite, finite_number
from models.door import (FRAME_GEOMS, GRASP_WELD, DoorGeometry, DoorIndex, DoorParams, door_angles, door_geometry,
                         engage_grasp, frame_boxes, grasp_check, grasp_engaged, grasp_force, latch_engaged,
                         release_grasp, update_latch, weld_force)
from models.robot import (ARM_JOINTS, FEET, FINGER_JOINTS, LEG_JOINTS, NQ, NU, NV, ROBOT_JOINTS, RobotParams,
                          build_pinocchio, effort_limits, from_pinocchio_velocity, position_limits, robot_xml,
                          speed_limits, standing_qpos, to_pinocchio)
from models.scene import build_scene, foot_contact_forces, reset_to_stand, scene_spec, sim_step

__all__ = [
    "ARM_JOINTS", "FEET", "all_finite", "finite_number", "FRAME_GEOMS", "GRASP_WELD", "engage_grasp", "grasp_check", "grasp_engaged",
    "grasp_force", "release_grasp", "FINGER_JOINTS", "LEG_JOINTS", "NQ", "NU", "NV", "ROBOT_JOINTS", "DoorGeometry",
    "DoorIndex", "DoorParams", "RobotParams", "build_pinocchio", "build_scene", "door_angles", "door_geometry",
    "effort_limits", "foot_contact_forces", "frame_boxes", "from_pinocchio_velocity", "latch_engaged",
    "position_limits",
    "reset_to_stand", "robot_xml", "scene_spec", "sim_step", "speed_limits", "standing_qpos", "to_pinocchio",
    "update_latch", "weld_force",
]
