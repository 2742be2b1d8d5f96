"""Grasp trials in the PyBullet world, as the VGN/GIGA clutter-removal benchmark runs them,
and ground-truth top-down grasps computed from an object's mesh.

A trial (`execute_grasp`):
 1. the hand appears at the pre-grasp pose, `candidates.approach_distance` back along the
    approach (the corridor the planner checked free), its fingers fully open
    (`sim.pregrasp_opening` "full", as VGN/GIGA) or at the grasp width plus `sim.open_margin`
    ("width"): any contact there -> collision_pregrasp;
 2. it moves along the approach to the grasp pose. `sim.approach_contact` says what a contact on
    the way does: "stop" (default; the benchmark's rule, VGN/GIGA clutter removal executes with
    `allow_contact=True`) halts the hand at its first contact, backs it off
    `sim.contact_backoff` and closes the fingers there, as a force-guarded move would; it
    aims `sim.approach_overshoot` past the grasp pose (default 2 cm; 0 is the benchmark's
    executor exactly), so that an object seen nearer than it is still ends up in the hand;
    "strict" lets the hand push objects but fails on touching the table or on being blocked
    short of the pose by more than 1 cm -> collision_approach;
 3. the fingers close with the gripper's force; no object touching a finger -> no_contact;
 4. the hand lifts `sim.lift_height`, back along the approach, or straight up when the approach
    is more than `sim.lift_vertical_above_deg` from vertical;
 5. after `sim.success_hold_s` held still, success when an object still touches the fingers and
    the gap is above `sim.success_min_gap_frac` of the maximum opening (else slipped). The
    grasped object is then removed, the rest left to settle, and objects pushed out of the
    workspace removed. `sim.pregrasp_check` false skips step 1's test.

`sim.protocol` "giga" runs GIGA's executor instead (`_trial_giga`, after ClutterRemovalSim.
execute_grasp with allow_contact=True in src/vgn/simulation.py and Gripper in btsim.py): no
overshoot, no backoff, no hold, and no pre-grasp test that can fire.
"""
from __future__ import annotations

import numpy as np
import trimesh

from ..errors import InputError
from ..geometry import backed_off, is_rigid, make_transform
from ..gripper import GripperGeometry
from ..types import Outcome

APPROACH_CONTACT_RULES = ("stop", "strict")
PREGRASP_OPENINGS = ("full", "width")
_BLOCKED_TOL = 0.01  # m, the hand counts as blocked when it ends this far from its target


def _move(world, T_from: np.ndarray, T_to: np.ndarray, stop_on: str) -> bool:
    """Drive the hand in a straight line, halting at the first contact with the table
    (`stop_on="table"`) or with anything (`"any"`), never (`"none"`); False when it halted."""
    s = world.cfg.sim
    dist = float(np.linalg.norm(T_to[:3, 3] - T_from[:3, 3]))
    n = max(1, int(np.ceil(dist / s.hand_step)))
    steps_per_waypoint = max(1, int(round(s.hand_step / s.hand_speed / s.time_step)))
    T = T_from.copy()
    for i in range(1, n + 1):
        T[:3, 3] = T_from[:3, 3] + (T_to[:3, 3] - T_from[:3, 3]) * (i / n)
        world.hand.set_target(T)
        world.step(steps_per_waypoint)
        if stop_on != "none":
            touching = world.hand.contacts()
            if touching and (stop_on == "any" or any(body == world.table for body, _ in touching)):
                return False
    world.step(steps_per_waypoint * 3)  # let the constraint catch up with the last waypoint
    return True


def _touched(world) -> tuple[int, ...]:
    """Instance ids (0 = the table) of what the hand touches now."""
    lut = world.body_to_instance()
    bodies = {body for body, _ in world.hand.contacts()}
    return tuple(sorted({0 if b == world.table else lut[b] for b in bodies if b == world.table or b in lut}))


def _wait_fingers(world, max_steps: int = 240) -> None:
    """Step until the fingers stop moving (closed on something or fully shut)."""
    last = world.hand.gap()
    for _ in range(0, max_steps, 10):
        world.step(10)
        g = world.hand.gap()
        if abs(g - last) < 1e-5:
            break
        last = g


# What GIGA's executor needs of the config (its values: none of our additions on top).
_GIGA_EXECUTOR = {"approach_contact": "stop", "pregrasp_opening": "full", "approach_overshoot": 0.0,
                  "contact_backoff": 0.0, "success_hold_s": 0.0, "pregrasp_check": False}


def execute_grasp(world, T_world_grasp: np.ndarray, width: float, aim_past: float = 0.0) -> Outcome:
    """One grasp trial in `world` (a `mrgpd.sim.World`); see the module docstring.

    T_world_grasp: (4,4) grasp pose (docs/FORMATS.md, "Frames").  width: the grasp's opening in metres.
    aim_past: m, the planner's guarded overshoot for this grasp (its `guarded_overshoot`): an
    approach that halts at its first contact aims this far past the pose (ours: at least
    sim.approach_overshoot), where sim.use_guarded_overshoot allows it; a blocked approach ignores it.
    """
    T_world_grasp = np.asarray(T_world_grasp, dtype=np.float64)
    if T_world_grasp.shape != (4, 4) or not np.all(np.isfinite(T_world_grasp)) or not is_rigid(T_world_grasp):
        raise InputError("T_world_grasp: expected a finite rigid 4x4 transform")
    s, g = world.cfg.sim, world.gripper
    for name, value, choices in (("approach_contact", s.approach_contact, APPROACH_CONTACT_RULES),
                                 ("pregrasp_opening", s.pregrasp_opening, PREGRASP_OPENINGS)):
        if value not in choices:
            raise InputError(f"sim.{name}: expected one of {', '.join(choices)}, got {value!r}")
    giga = s.protocol == "giga"
    if giga:
        for name, value in _GIGA_EXECUTOR.items():
            if getattr(s, name) != value:
                raise InputError(f"sim.{name}: GIGA's executor (sim.protocol giga) needs {value!r}, "
                                 f"got {getattr(s, name)!r}")
    aim_past = float(aim_past) if s.use_guarded_overshoot else 0.0
    if not (np.isfinite(aim_past) and 0.0 <= aim_past <= 0.1):
        raise InputError(f"aim_past: expected 0 to 0.1 m past the grasp pose, got {aim_past}")
    width = float(width) if np.isfinite(width) else g.max_width
    opening = g.max_width if s.pregrasp_opening == "full" else float(
        np.clip(width + s.open_margin, g.min_width, g.max_width))
    T_pre = backed_off(T_world_grasp, world.cfg.candidates.approach_distance)
    world.hand.spawn(T_pre, opening)
    try:
        outcome = (_trial_giga if giga else _trial)(world, T_pre, T_world_grasp, aim_past)
    finally:
        world.hand.remove()
    if outcome.success:
        world.remove_object(outcome.instance_id)
    world.settle_and_clear()
    return outcome


def _trial(world, T_pre: np.ndarray, T_world_grasp: np.ndarray, aim_past: float = 0.0) -> Outcome:
    s, g, hand = world.cfg.sim, world.gripper, world.hand
    approach = T_world_grasp[:3, 2]
    if s.pregrasp_check:
        world.client.performCollisionDetection()
        if hand.contacts():
            return Outcome(False, "collision_pregrasp", touched=_touched(world))
    touched: tuple[int, ...] = ()
    if s.approach_contact == "stop":
        T_aim = T_world_grasp.copy()
        T_aim[:3, 3] += max(s.approach_overshoot, aim_past) * approach
        if not _move(world, T_pre, T_aim, stop_on="any"):
            # Halted on a contact: back off a little, as a guarded move does, so that the fingers
            # are not held by friction on what the hand touched, and close there.
            touched = _touched(world)
            T_halt = hand.pose()
            T_back = T_halt.copy()
            T_back[:3, 3] -= s.contact_backoff * approach
            _move(world, T_halt, T_back, stop_on="none")
    else:
        if (not _move(world, T_pre, T_world_grasp, stop_on="table")
                or np.linalg.norm(hand.pose()[:3, 3] - T_world_grasp[:3, 3]) > _BLOCKED_TOL):
            return Outcome(False, "collision_approach", touched=_touched(world),
                           approach_short_m=_short(hand, T_world_grasp))
    short = _short(hand, T_world_grasp)
    hand.close()
    _wait_fingers(world)
    touching = hand.finger_contacts()
    touching.pop(world.table, None)
    if not touching:
        return Outcome(False, "no_contact", width=hand.gap(), touched=touched, approach_short_m=short)
    # Lift back along the approach, or straight up for approaches far from vertical.
    angle_from_vertical = np.degrees(np.arccos(np.clip(-approach[2], -1.0, 1.0)))
    lift = np.array([0.0, 0.0, 1.0]) if angle_from_vertical > s.lift_vertical_above_deg else -approach
    T_lift = hand.pose()
    T_lift[:3, :3] = T_world_grasp[:3, :3]
    T_up = T_lift.copy()
    T_up[:3, 3] += s.lift_height * lift
    _move(world, T_lift, T_up, stop_on="none")
    world.step(int(s.success_hold_s / s.time_step))
    gap = hand.gap()
    held = {b: f for b, f in hand.finger_contacts().items() if b != world.table}
    lut = world.body_to_instance()
    held_bodies = sorted((b for b in held if b in lut), key=lambda b: -len(held[b]))
    if not held_bodies or gap <= s.success_min_gap_frac * g.max_width:
        return Outcome(False, "slipped", width=gap, touched=touched, approach_short_m=short)
    return Outcome(True, "success", instance_id=lut[held_bodies[0]], width=gap, touched=touched,
                   approach_short_m=short)


# ---- GIGA's executor --------------------------------------------------------------------------
GIGA_CLOSE_S = 0.5          # btsim.py Gripper.move: 0.5 s of simulation after setting the targets
GIGA_FINGER_SPEED = 0.2     # m/s, the finger joints' velocity limit in the Panda URDF (see the report)


def _move_giga(world, T_to: np.ndarray, abort_on_contact: bool) -> bool:
    """btsim.py Gripper.move_tcp_xyz: from the hand's current pose (its rotation kept) towards
    T_to's position in int(distance / hand_step) equal waypoints, each held for
    int(waypoint length / hand_speed / time_step) steps, no settling after the last; with
    `abort_on_contact`, stop after the first waypoint at which PyBullet reports any contact of
    the hand (Gripper.detect_contact: every point getContactPoints gives). False when it stopped."""
    s, hand = world.cfg.sim, world.hand
    T = hand.pose()
    diff = T_to[:3, 3] - T[:3, 3]
    n = int(np.linalg.norm(diff) / s.hand_step)
    if n == 0:  # GIGA divides by n here; a move shorter than one waypoint is no move
        return True
    step = diff / n
    steps_per_waypoint = int(np.linalg.norm(step) / s.hand_speed / s.time_step)
    for _ in range(n):
        T[:3, 3] += step
        hand.set_target(T)
        world.step(steps_per_waypoint)
        if abort_on_contact and hand.contacts(penetration=np.inf):
            return False
    return True


def _trial_giga(world, T_pre: np.ndarray, T_world_grasp: np.ndarray, aim_past: float = 0.0) -> Outcome:
    """GIGA's execute_grasp (src/vgn/simulation.py) with allow_contact=True, as its clutter-removal
    experiment calls it, on the hand spawned fully open at the pre-grasp pose.

    Its pre-grasp test reads PyBullet's contacts before any physics step has run with the hand
    in the world, so it finds none; here there is no test. The hand moves to the grasp pose,
    halting at the first contact; the fingers close for 0.5 s whatever touched what; the hand
    retreats to 0.1 m from the grasp pose, straight up when the approach is more than 60 degrees
    from vertical, else back along the approach; success when anything touches the hand and
    the gap is above success_min_gap_frac (0.1) of the maximum opening, tested at once. The
    object lifted is the first object among the contacts (GIGA: the first contact's body).
    `aim_past`: the move aims that far past the grasp pose (the planner's guarded overshoot;
    GIGA's network gives none, so 0 is GIGA's executor exactly)."""
    s, g, hand = world.cfg.sim, world.gripper, world.hand
    approach = T_world_grasp[:3, 2]
    touched: tuple[int, ...] = ()
    T_aim = T_world_grasp.copy()
    T_aim[:3, 3] += aim_past * approach
    if not _move_giga(world, T_aim, abort_on_contact=True):
        touched = _touched(world)
    short = _short(hand, T_world_grasp)
    hand.close(speed=GIGA_FINGER_SPEED)
    world.step(int(GIGA_CLOSE_S / s.time_step))
    closed_on = {b for b in hand.finger_contacts() if b != world.table}
    angle_from_vertical = np.degrees(np.arccos(np.clip(-approach[2], -1.0, 1.0)))
    T_retreat = T_world_grasp.copy()
    if angle_from_vertical > s.lift_vertical_above_deg:
        T_retreat[:3, 3] += s.lift_height * np.array([0.0, 0.0, 1.0])
    else:
        T_retreat[:3, 3] -= s.lift_height * approach
    _move_giga(world, T_retreat, abort_on_contact=False)
    gap = hand.gap()
    lut = world.body_to_instance()
    contacts = world.client.getContactPoints(bodyA=hand.body)
    held = [p[2] for p in contacts if p[2] in lut]
    if not held or gap <= s.success_min_gap_frac * g.max_width:
        return Outcome(False, "slipped" if closed_on else "no_contact", width=gap, touched=touched,
                       approach_short_m=short)
    return Outcome(True, "success", instance_id=lut[held[0]], width=gap, touched=touched, approach_short_m=short)


def _short(hand, T_world_grasp: np.ndarray) -> float:
    """How far (m) the hand is short of the grasp pose along its approach (negative: past it)."""
    return float((T_world_grasp[:3, 3] - hand.pose()[:3, 3]) @ T_world_grasp[:3, 2])


def top_down_grasp(mesh_world: trimesh.Trimesh, gripper: GripperGeometry, table_clearance: float = 0.008,
                   samples: int = 4000, seed: int = 0) -> tuple[np.ndarray, float]:
    """A top-down grasp (approach = -z world) across the object's narrowest horizontal side.

    The fingertips go `finger_depth` - 1 cm below the object's top (never closer than
    `table_clearance` to the table), so the palm stays 1 cm above the object. The closing
    direction minimises the object's extent within the slab the fingers span; the grasp is
    centred on that extent. Returns (T_world_grasp (4,4), width in metres: the object's extent
    along the closing direction within the hand's height band).
    """
    pts, _ = trimesh.sample.sample_surface(mesh_world, samples, seed=seed)
    pts = np.vstack([pts, mesh_world.vertices])
    z_top = float(pts[:, 2].max())
    tip_z = max(z_top - (gripper.finger_depth - 0.01), table_clearance)
    slab = pts[pts[:, 2] >= tip_z]
    xy = slab[:, :2]
    angles = np.linspace(0.0, np.pi, 180, endpoint=False)
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)          # candidate closing directions
    proj = xy @ dirs.T                                                   # (P, A)
    extent = proj.max(axis=0) - proj.min(axis=0)
    d = dirs[int(np.argmin(extent))]
    e = np.array([-d[1], d[0]])                                          # in-plane, along the hand height
    e_c = float(np.median(xy @ e))
    band = np.abs(xy @ e - e_c) <= gripper.hand_height / 2
    pd = (xy[band] if band.any() else xy) @ d
    d_c = 0.5 * (pd.max() + pd.min())
    width = float(pd.max() - pd.min())
    centre_xy = d_c * d + e_c * e
    y_axis = np.r_[d, 0.0]
    z_axis = np.array([0.0, 0.0, -1.0])
    x_axis = np.cross(y_axis, z_axis)
    T = make_transform(np.stack([x_axis, y_axis, z_axis], axis=1),
                       np.r_[centre_xy, tip_z + gripper.finger_depth / 2])
    return T, width
