"""gpd_ros/GraspConfig and GraspConfigList (position, approach, binormal, axis as
geometry_msgs/Point and Vector3, width and score as std_msgs/Float32, sample: the target's
nearest point), in GPD's hand frame."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..gripper import GripperGeometry
from ..types import GraspSet
from .common import _header, _vec, _xyz


# ---- GPD -----------------------------------------------------------------------------------
def to_gpd(grasps: GraspSet, gripper: GripperGeometry, samples: np.ndarray) -> list[dict]:
    """gpd_ros/GraspConfig dicts, one per grasp, every field of the message and nothing else:
    `position` (geometry_msgs/Point) GPD's hand base, m; unit `approach`, `binormal`, `axis`
    (geometry_msgs/Vector3, GPD's hand axes: our z, y, -x); `width` (std_msgs/Float32) the opening,
    m; `score` (std_msgs/Float32); `sample` (geometry_msgs/Point): the target's observed point
    nearest the grasp centre (GPD's is the cloud point its hand search started from; mrgpd does
    not keep that point, so this is the closest stand-in it can state). All in grasps.frame;
    samples: (N,3) in that frame."""
    d = grasps.to_gpd(gripper.base_to_grasp_center)
    samples = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    return [{"position": _xyz(d["position"][i]), "approach": _xyz(d["approach"][i]),
             "binormal": _xyz(d["binormal"][i]), "axis": _xyz(d["axis"][i]),
             "width": {"data": float(d["width"][i])}, "score": {"data": float(d["score"][i])},
             "sample": _xyz(samples[i])} for i in range(len(grasps))]


def to_gpd_list(grasps: GraspSet, gripper: GripperGeometry, samples: np.ndarray, frame_id: str | None = None,
                stamp: tuple[int, int] = (0, 0)) -> dict:
    """A gpd_ros/GraspConfigList dict: `header` (frame_id, default grasps.frame; stamp) and
    `grasps`, to_gpd's GraspConfigs."""
    return {"header": _header(grasps.frame if frame_id is None else frame_id, stamp),
            "grasps": to_gpd(grasps, gripper, samples)}


def from_gpd(configs, gripper: GripperGeometry, frame: str = "world", instance_ids=None) -> GraspSet:
    """Grasps (grasp frame, in `frame`) from gpd_ros/GraspConfig dicts, or a GraspConfigList dict
    ({header, grasps}). instance_ids: (N,) the target of each (the document's `grasp_info`); 0s
    where not given."""
    try:
        if isinstance(configs, dict):
            configs = configs["grasps"]
        if not configs:
            return GraspSet.empty(frame)
        d = {k: np.array([_vec(c[k]) for c in configs], dtype=np.float64)
             for k in ("position", "approach", "binormal", "axis")}
        for k in ("width", "score"):
            d[k] = np.array([float(c[k]["data"]) for c in configs], dtype=np.float64)
        ids = np.zeros(len(configs), dtype=np.int64) if instance_ids is None else np.asarray(instance_ids, np.int64)
        if ids.shape != (len(configs),):
            raise ValueError(f"{ids.shape[0] if ids.ndim else 1} instance ids for {len(configs)} grasps")
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"gpd grasps: not GraspConfig-shaped ({type(e).__name__}: {e})") from None
    return GraspSet.from_gpd(d, gripper.base_to_grasp_center, frame).with_instance_ids(ids)


def nearest_object_points(grasps_world: GraspSet, objects) -> np.ndarray:
    """(N,3) world: per grasp, the point of its target object (ObjectCloud with that instance id)
    nearest the grasp centre; the grasp centre itself where the target has no cloud."""
    from scipy.spatial import cKDTree  # lazy: 0.5 s, and the CLI reads this module to build its parser

    out = grasps_world.positions.copy()
    for o in objects:
        sel = np.flatnonzero(grasps_world.instance_ids == o.instance_id)
        if len(sel) and len(o.points):
            _, j = cKDTree(o.points).query(out[sel])
            out[sel] = o.points[j]
    return out
