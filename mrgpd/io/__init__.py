"""Our file formats: what is read is checked, what is written is written safely (docs/FORMATS.md).

    files    the one bounded reader and the one atomic writer every other module goes through
    images   PNG colour, id and mask images (pixel budgets from the header)
    depth    depth images (16-bit PNG, float .npy/.exr)
    camera   intrinsics, extrinsics and the stated table height
    scenes   recorded scene folders, objects.json, colour/depth/camera files given one by one
    clouds   .pcd/.ply point clouds and the checks every cloud input shares

The names below are the package's interface (`from mrgpd import io; io.read_scene(...)`).
The output formats a planner consumes (moveit, gpd, graspnet) are mrgpd.formats; the 3D view
mrgpd.vis3d.
"""
from __future__ import annotations

from .files import (MAX_JSON_BYTES, MAX_CLOUD_BYTES, MAX_MESH_BYTES, check_file, confined_path,
                    read_bytes_limited, read_json, check_replaceable, atomic_write_bytes, atomic_write_text,
                    npz_bytes, append_text)
from .images import (png_header, check_image_budget, read_exclude_mask, decode_png, MAX_MASK_BYTES,
                     parse_labels, instance_masks_from_png, read_instance_masks)
from .depth import (MAX_RANGE_M, decode_depth, decode_float_depth, DEPTH_NAMES, read_depth_file)
from .camera import (FOCAL_RANGE, check_intrinsics_sense, parse_camera, parse_table_height, parse_intrinsics,
                     MAX_SKEW, check_camera_matrix)
from .scenes import (read_rgbd_files, scene_depth_path, parse_objects, MESHES_DIR, mesh_roots,
                     object_set_path, object_set_folders, check_mesh_paths, build_frame, read_scene,
                     read_configured_scene, write_scene, list_scenes)
from .clouds import (CLOUD_SUFFIXES, is_cloud_path, finite_points, check_cloud_scale, read_cloud, write_cloud)

__all__ = ["MAX_JSON_BYTES", "MAX_CLOUD_BYTES", "MAX_MESH_BYTES", "check_file", "confined_path",
           "read_bytes_limited", "read_json", "check_replaceable", "atomic_write_bytes", "atomic_write_text",
           "npz_bytes", "append_text", "png_header", "check_image_budget", "read_exclude_mask", "decode_png",
           "MAX_MASK_BYTES", "parse_labels", "instance_masks_from_png", "read_instance_masks", "MAX_RANGE_M",
           "decode_depth", "decode_float_depth", "DEPTH_NAMES", "read_depth_file", "FOCAL_RANGE",
           "check_intrinsics_sense", "parse_camera", "parse_table_height", "parse_intrinsics", "MAX_SKEW",
           "check_camera_matrix", "read_rgbd_files", "scene_depth_path", "parse_objects", "MESHES_DIR",
           "mesh_roots", "object_set_path", "object_set_folders", "check_mesh_paths", "build_frame",
           "read_scene", "read_configured_scene", "write_scene", "list_scenes", "CLOUD_SUFFIXES", "is_cloud_path",
           "finite_points", "check_cloud_scale", "read_cloud", "write_cloud"]
