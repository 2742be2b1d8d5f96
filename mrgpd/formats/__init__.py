"""Grasps in the shapes other planners read, and readers for each (round trips in tests/test_formats.py;
tests/test_ros_messages.py builds the ROS ones into the real message types). One module per format,
each naming the message definitions it mirrors:

    common    formats and their hand frames, ROS frame ids and message pieces, grasp_info
    moveit    moveit_msgs/Grasp and the planning scene's moveit_msgs/CollisionObject entries
    graspnet  graspnetAPI's GraspGroup array (N,17)
    gpd       gpd_ros/GraspConfigList
    glb       the 3D view's scene as binary glTF 2.0, +y up (not imported here: it loads trimesh,
              0.7 s, which the CLI's start does not need; `from mrgpd.formats.glb import ...`)

Poses are in the caller's frame ('world' or 'camera'; each header names it by its ROS frame id,
config `output.world_frame_id` / `output.camera_frame_id`); the hand frames come from the gripper
file (GripperGeometry.T_grasp_frame). Distances in metres, forces in newtons.
"""
from __future__ import annotations

from .common import (FORMATS, FRAME_ID, OBJECT_ID_PREFIX, resolve_output, check_frame_id, frame_id_of,
                     object_id, instance_of, grasp_info)
from .moveit import (SUPPORT_ID, SUPPORT_THICKNESS, SUPPORT_MARGIN, to_moveit, collision_objects, from_moveit)
from .graspnet import (GRASPNET_COLUMNS, to_graspnet, graspnet_bytes, read_graspnet)
from .gpd import (to_gpd, to_gpd_list, from_gpd, nearest_object_points)

__all__ = ["FORMATS", "FRAME_ID", "OBJECT_ID_PREFIX", "resolve_output", "check_frame_id", "frame_id_of",
           "object_id", "instance_of", "grasp_info", "SUPPORT_ID", "SUPPORT_THICKNESS", "SUPPORT_MARGIN",
           "to_moveit", "collision_objects", "from_moveit", "GRASPNET_COLUMNS", "to_graspnet",
           "graspnet_bytes", "read_graspnet", "to_gpd", "to_gpd_list", "from_gpd", "nearest_object_points"]
