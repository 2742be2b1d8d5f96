"""Configuration: YAML files in `configs/` loaded into typed dataclasses.

The dataclass defaults below are the one source of defaults; `configs/default.yaml`
lists the same values (a test keeps them equal). Overrides come as `a.b=value`
strings (the CLI's `--set`); values are parsed with YAML's safe loader and then
checked against the field's type; nothing is ever `eval`ed.

Configs are frozen: a `Config` is never changed in place, so one handed to a worker, a
pipeline or a saved run stays what it was. A changed copy comes from `with_values(cfg,
{"sim.objects": 3})`, which checks types and values as YAML and `--set` do, or from
`dataclasses.replace` on one section where code holds only that section.
"""
from __future__ import annotations

import dataclasses
import math
import re
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import InputError


@dataclass(frozen=True)
class CameraConfig:
    """The simulated camera (and the default intrinsics of recorded scenes)."""

    width: int = 640
    height: int = 480
    fx: float = 540.0
    fy: float = 540.0
    cx: float = 320.0
    cy: float = 240.0
    near: float = 0.05          # m, renderer clipping planes
    far: float = 2.0
    depth_scale: float = 1000.0  # depth.png units per metre
    # Default view like GIGA's side view: the angle from vertical and the
    # distance to the workspace centre; azimuth drawn per scene.
    polar_deg: float = 60.0
    distance: float = 0.6
    azimuth_deg: float = 0.0
    randomize_view: bool = False      # jitter polar/azimuth/distance (segmentation training data)
    polar_jitter_deg: float = 15.0
    distance_jitter: float = 0.1
    # When the azimuth is drawn: "attempt" (every render of a round sees the scene from a new
    # side), "round" (once per scene, then fixed for the round) or "fixed" (azimuth_deg, no draw).
    azimuth_draw: str = "attempt"
    target_height: float = 0.0        # m above the table top that the default view looks at
    noise: str = "gamma"             # none | gaussian | gamma (GIGA's dex-net style noise) | realsense | kinect
    gaussian_sigma: float = 0.001    # m
    gamma_shape: float = 1000.0      # multiplicative Gamma(k, 1/k) noise per image; larger = weaker
    gp_rate: float = 0.5             # probability of adding GIGA's correlated noise to an image
    gp_sigma: float = 0.005          # m, std of the correlated noise
    gp_scale: float = 4.0            # the correlated noise grid is this many times coarser than the image
    gp_interpolation: str = "bicubic"  # how that grid is upsampled: bicubic | bilinear (GIGA's)


@dataclass(frozen=True)
class RenderConfig:
    """Domain-randomised rendering for `mrgpd record` (mrgpd.sim.randomize); off by default, and
    then nothing here is used. Ranges are [low, high], drawn uniformly per scene."""

    randomize: bool = False
    # scene: the --scene-type's pile or packed generator; mixed: objects standing, lying,
    # touching and stacked (mrgpd.sim.randomize.SceneRandomizer.reset_mixed)
    arrangement: str = "scene"
    texture_prob: float = 0.7         # an object gets a procedural texture (else a flat random colour)
    table_texture_prob: float = 0.7   # the table gets one (else a flat random colour)
    texture_size: int = 128           # px, side of each texture image
    distractors_max: int = 3          # flat surfaces (sheets, mats) on the table, 0..this many
    background_prob: float = 0.8      # a floor and walls around the table (else the renderer's void)
    fx_range: list = field(default_factory=lambda: [380.0, 620.0])  # px at 640 wide (scaled with camera.width)
    principal_jitter: float = 12.0    # px, cx and cy off the image centre
    distance_range: list = field(default_factory=lambda: [0.4, 1.2])  # m, camera to the look-at point
    polar_range_deg: list = field(default_factory=lambda: [0.0, 65.0])  # 0 = overhead
    roll_deg: float = 10.0            # +- camera roll about its optical axis
    target_jitter: float = 0.05       # m, look-at point off the workspace centre
    light_elevation_deg: list = field(default_factory=lambda: [20.0, 90.0])
    ambient_range: list = field(default_factory=lambda: [0.3, 0.8])
    diffuse_range: list = field(default_factory=lambda: [0.2, 0.8])
    specular_range: list = field(default_factory=lambda: [0.0, 0.5])
    shadow_prob: float = 0.8


MAX_SCENE_OBJECTS = 30  # more do not fit the 30 cm workspace: placement would only try and drop them


@dataclass(frozen=True)
class SimConfig:
    """The PyBullet world, scenes and grasp execution."""

    # mrgpd | giga | strict. "giga" is a preset (configs/protocols/giga.yaml, applied under the
    # config file and --set) plus GIGA's own scene generation, executor and round rules where they
    # are not values (mrgpd.sim.world, mrgpd.sim.execution, mrgpd.eval.trials); "strict" only a
    # preset of the executor keys below (configs/protocols/strict.yaml).
    protocol: str = "mrgpd"
    scene_type: str = "pile"          # pile | packed
    objects: int = 5
    split: str = "train"              # train | test | unseen (random_urdfs 500-999)
    # One objects.yaml, or a list of them drawn together: each entry a path, or
    # {file: PATH, weight: W, classes: {THEIR_CLASS: OUR_CLASS, "*": object}} (mrgpd.sim.objects).
    object_set: str | list = "meshes/objects.yaml"
    time_step: float = 1.0 / 240.0
    workspace_size: float = 0.30      # m, square workspace on the table, centred at origin
    drop_height: float = 0.2          # m, pile scenes drop objects from about this height
    settle_max_steps: int = 2000
    settle_speed: float = 0.005       # m/s, considered still below this
    lift_height: float = 0.10         # m
    lift_vertical_above_deg: float = 60.0  # lift straight up when approach is further from vertical
    success_min_gap_frac: float = 0.10     # finger gap above this fraction of max width
    hand_speed: float = 0.10          # m/s of the free-floating hand
    hand_step: float = 0.002          # m between waypoints of a hand motion
    # The pre-grasp opening: "full" (the maximum, as VGN/GIGA open the hand; the candidates were
    # checked for collision fully open) or "width" (the grasp width plus open_margin).
    pregrasp_opening: str = "full"
    open_margin: float = 0.02         # m, "width" opens the fingers to the grasp width plus this
    # What a contact on the approach does: "stop" halts the hand and closes there (the VGN/GIGA
    # clutter-removal rule, allow_contact=True); "strict" fails on the table or when blocked.
    approach_contact: str = "stop"
    contact_backoff: float = 0.003    # m, "stop" backs the halted hand off this far before closing
    # m, "stop" aims this far past the grasp pose, halting at the first contact as before: a
    # guarded move to contact, which reaches an object seen nearer than it is (depth noise).
    # 0 is the benchmark's executor exactly (the hand aims at the grasp pose).
    approach_overshoot: float = 0.02
    # "stop" aims at least the planner's guarded overshoot past the pose (a grasp's
    # `guarded_overshoot`: the range error's part along the approach, candidates.depth_tolerance);
    # false: the pose (plus approach_overshoot) only, as for a planner that gives none.
    use_guarded_overshoot: bool = True
    pregrasp_check: bool = True       # fail a trial whose hand touches anything at the pre-grasp pose
    success_hold_s: float = 0.25      # s the lifted hand holds still before the success test
    solver_iterations: int = 150
    object_friction: float = 0.8
    table_friction: float = 0.6
    pile_box_size: float = 0.16       # m, inner side of the box the pile is dropped into
    packed_margin: float = 0.04       # m, packed object centres stay this far inside the workspace
    packed_gap: float = 0.004         # m, minimum gap between packed objects
    packed_attempts: int = 12         # placement tries per object ("giga": per scene, as GIGA)
    # Each placed object's size is its mesh's times a factor drawn from U(lo, hi) (lo == hi: no draw).
    object_scale_pile: list = field(default_factory=lambda: [1.0, 1.0])
    object_scale_packed: list = field(default_factory=lambda: [1.0, 1.0])


@dataclass(frozen=True)
class PerceptionConfig:
    """Depth to clouds: workspace crop, voxels, normals (world frame), and the table (support
    plane, mrgpd.support_plane) that the candidates, the segmenters and the judges share."""

    # The floor of the crop lies well below the table: a depth scale error of a few per cent
    # moves the whole table several centimetres along the rays, and the planner needs it seen
    # (it is the plane every hand is checked against).
    workspace_min: list = field(default_factory=lambda: [-0.2, -0.2, -0.06])
    workspace_max: list = field(default_factory=lambda: [0.2, 0.2, 0.3])
    voxel_size: float = 0.003         # m
    normal_radius: float = 0.015      # m, Open3D hybrid search radius
    normal_max_nn: int = 30
    min_object_points: int = 30       # object clouds with fewer points are dropped
    # World z (m) of the table top when the set-up knows it: each depth image is then scaled so
    # that the table it shows lies there, which undoes a whole-image depth scale error (the
    # benchmark's Gamma noise; mrgpd.depth_scale). None: the height the input states, if any
    # (a recorded scene's camera.json, the simulator's frames).
    table_height: float | None = None
    # Use a known table height (the one above, else the input's) to calibrate the depth scale.
    # false (--no-table-prior, the service's table_prior: false): depth is taken as measured.
    table_prior: bool = True
    # Range scales (measured / true range) outside this are reported with a warning, not applied.
    depth_scale_range: list = field(default_factory=lambda: [0.9, 1.1])
    # m, RANSAC inlier distance of the table plane (its smallest band): the planner's, the
    # geometric segmenter's and the observed judge's.
    table_distance: float = 0.005
    # The plane must hold this fraction of the points to be a table (the planner's and the
    # observed judge's; the geometric segmenter has its own, segmentation.plane_min_fraction).
    table_min_fraction: float = 0.2
    # The target box [xmin, ymin, zmin, xmax, ymax, zmax] (m, world frame): points outside it stay
    # obstacles but are never grasped (a robot's fingers or a bin's rim in view). None: no box.
    workspace: list | None = None


def parse_workspace(value, where: str) -> list[float] | None:
    """A workspace box [xmin, ymin, zmin, xmax, ymax, zmax] (6 finite numbers, min < max), or None."""
    if value is None:
        return None
    if isinstance(value, str):
        value = [v for v in value.replace(" ", "").split(",") if v]
    try:
        box = [float(v) for v in value]
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected xmin,ymin,zmin,xmax,ymax,zmax (numbers), got {value!r}") from None
    if len(box) != 6 or not all(abs(v) < float("inf") for v in box):
        raise InputError(f"{where}: expected 6 finite numbers xmin,ymin,zmin,xmax,ymax,zmax, got {value!r}")
    if not all(box[i] < box[i + 3] for i in range(3)):
        raise InputError(f"{where}: each min must be below its max, got {box}")
    return box


@dataclass(frozen=True)
class CandidatesConfig:
    """GPD's candidate generation (see mrgpd.candidates)."""

    num_samples: int = 500
    num_orientations: int = 8         # hand rotations about the curvature axis (within the approach cone)
    num_finger_placements: int = 10   # hand offsets along the closing direction
    approach_cone_deg: float = 55.0   # approaches within this angle of the camera's line of sight (180: GPD's fan)
    topdown_cone_deg: float = 20.0    # ... or within this angle of straight down onto the table (0: off)
    frame_radius: float = 0.01        # m, neighbourhood of a sample for its local frame
    axis_radius: float = 0.04         # m, wider neighbourhood that picks the hand axis on flat patches
    init_bite: float = 0.01           # m, fingertips this far past the sample before the push
    approach_step: float = 0.005      # m, push-forward step along the approach
    min_points_closing: int = 40      # observed points needed in the closing region (3 mm voxels)
    min_grasp_depth: float = 0.02     # m, closing points must reach this far in from the fingertips
    # m, the same where the table stopped the push: the fingertips are down at the table, so an
    # object flatter than min_grasp_depth (a bar lying down) is held over its whole height.
    min_grasp_depth_at_table: float = 0.008
    # m, the pre-grasp offset: the hand comes in along its approach from this far back, and that
    # path must be free too; the simulator's hand starts there, MoveIt's pre_grasp_approach is it.
    approach_distance: float = 0.05
    point_radius: float = 0.0015      # m, each observed point is a solid of this radius for collision
    table_remove: bool = True         # find the table plane (perception.table_*) in scene clouds and drop it
    table_clearance: float = 0.002    # m, the hand must stay this far above the table plane
    # m, the open hand at the pre-grasp (approach_distance back along the approach) must stay this
    # far above the table plane: a table seen through depth noise can be higher than it looks.
    pregrasp_table_clearance: float = 0.015
    friction_deg: float = 20.0        # antipodal friction cone half-angle
    antipodal_min_contacts: int = 6   # contact points needed on each finger (GPD: 6)
    contact_thresh: float = 0.003     # m, contact zone depth behind each finger's first contact
    seed: int = 0
    min_samples_per_object: int = 60  # the pipeline shares num_samples among objects, at least this each
    # The depth camera's range scale error d, a fraction of the range (one scale per view, as the
    # benchmark's Gamma noise, sd 3 %; see mrgpd.candidates.depth_tolerance). Among each target's
    # depth_tolerance_top_k best-scored candidates, those whose pose, backed off along its
    # approach where need be, stays free and holds its target with the scene scaled about the
    # camera anywhere in [1 - d, 1 + d] are chosen first. 0: off.
    depth_tolerance: float = 0.03
    # The same after the depth scale was calibrated against a known table (mrgpd.depth_scale):
    # what the one-scale model leaves (the benchmark's correlated noise of 5 mm, 1 % at 0.6 m).
    depth_tolerance_calibrated: float = 0.01
    depth_tolerance_top_k: int = 32
    # Views no table calibrated: grasps tolerant at this wider fraction come before those tolerant
    # only at depth_tolerance (a third of the benchmark's Gamma draws lie beyond 3 %); 0: off.
    depth_tolerance_wide: float = 0.06
    # Views no table calibrated, when true: at each fraction the tolerant grasps that also, with
    # the scene the whole fraction farther than measured (the hand then shallowest on its target),
    # close one pad on antipodal_min_contacts observed target points whose normals face it within
    # friction_deg (GPD's half grasp) come first; a shallow hand holds a top face and nothing to
    # squeeze. Off by default: with the scorer shipped since session 20 it gains no top-1 offline
    # (0.67 either way, collision-free 0.825 -> 0.811); with the earlier one it took top-1 from
    # 0.66 to 0.72 (docs/RESULTS.md, "The far-scene contacts").
    depth_tolerance_far_contacts: bool = False


@dataclass(frozen=True)
class DescriptorsConfig:
    """GPD's grasp images (see mrgpd.descriptors.grasp_images)."""

    image_size: int = 60
    channels: int = 15                # 15 (normals, depth, occluded space per view) or 3 (normals, one view)
    # Image volume in the hand frame; 0 = derived from the gripper as GPD's defaults are:
    # depth = finger depth + 1 cm (from the hand base), width = max opening + 2 fingers,
    # half-height = hand height.
    volume_depth: float = 0.0         # m, along the approach from the hand base
    volume_width: float = 0.0         # m, along the closing direction, centred
    volume_half_height: float = 0.0   # m, half extent along the hand axis
    shadow_resolution: int = 10       # occluded-space grid cells per volume axis
    shadow_pixel_deg: float = 0.25    # angular bin of the z-buffer built from the cloud
    dtype: str = "uint8"              # uint8 (0..255, GPD's storage) | float32 (0..1)


@dataclass(frozen=True)
class ScoringConfig:
    """Grasp scoring (see mrgpd.scoring)."""

    kind: str = "cnn"                 # cnn | antipodal
    weights: str = ""                 # empty = the weights shipped in the package
    batch_size: int = 128             # images per forward pass (larger: more memory, no faster on CPU)
    # torch threads for the CNN on CPU while it scores (0 = leave torch's setting). On this
    # 2-vCPU machine one thread is fastest (0.46 s vs 2.3 s for 1,748 images in bf16 with two).
    cpu_threads: int = 1
    # kind=antipodal takes its friction cone and contact counts from the candidates section.


@dataclass(frozen=True)
class SegmentationConfig:
    kind: str = "maskrcnn"            # maskrcnn | oracle | geometric
    weights: str = ""                 # empty = the weights shipped in the package
    # What the network sees (mrgpd.segmentation.inputs): rgb | depth | rgbd. Weights record
    # theirs; loading weights of another input is refused.
    input: str = "rgbd"
    depth_normals: bool = True        # depth and rgbd: surface-normal channels beside the depth
    depth_range: float = 0.25         # m, the depth channel spans +- this about the image's median depth
    norm: str = "group"               # group | batch
    weight_std: bool = False          # weight-standardised convolutions in the backbone (with GroupNorm)
    input_width: int = 320            # the network runs at this resolution
    input_height: int = 240
    score_thresh: float = 0.5
    mask_thresh: float = 0.5
    nms_thresh: float = 0.5           # box NMS of the detections (per class, or across classes with object_scores)
    # Detections scored by objectness, 1 - p(background), labelled by their likeliest class, one
    # NMS across classes (mrgpd.segmentation.maskrcnn.object_scored_detections); false: torchvision's
    # per-class scores and NMS, where an object whose probability splits between classes is lost
    # (shipped weights, rendered pile: class-agnostic recall 0.59 per class, 0.86 by objectness).
    object_scores: bool = True
    max_detections: int = 50
    exclusive_masks: bool = True      # each pixel to the best-scored mask only
    min_exclusive_fraction: float = 0.5  # drop a mask keeping less of its pixels (a duplicate)
    rpn_pre_nms_top_n: int = 500      # proposals per level before NMS, at inference
    rpn_post_nms_top_n: int = 200     # proposals kept after NMS, at inference
    box_batch_size_per_image: int = 128  # sampled RoIs per training image
    # Training cost (not stored with the weights): RPN proposals before/after NMS per level and
    # image, the anchors sampled for the RPN loss, channels-last memory, and a folder of decoded,
    # resized training images (empty: off) that later epochs and runs read instead of the PNGs.
    rpn_pre_nms_top_n_train: int = 1000
    rpn_post_nms_top_n_train: int = 300
    rpn_batch_size_per_image: int = 256
    channels_last: bool = False
    train_cache: str = ""
    mask_head_channels: int = 256     # mask head: layers x (3x3 conv, GroupNorm, ReLU)
    mask_head_layers: int = 4
    # The network's size (stored with the weights): a pre-activation ResNet of this depth (50, 26
    # or 14) whose first stage is this wide, the FPN's channels and the box head's width. The
    # default is MR-GPD's ResNet-50 + FPN; smaller ones train faster (the tests' networks).
    backbone_depth: int = 50
    backbone_width: int = 64
    fpn_channels: int = 256
    box_head_size: int = 1024
    # geometric segmenter: table plane (inlier distance perception.table_distance) + Euclidean clustering.
    # The plane must hold this fraction of the points: the segmenter's own, looser than the
    # planner's perception.table_min_fraction.
    plane_min_fraction: float = 0.1
    cluster_eps: float = 0.01         # m, DBSCAN neighbourhood radius
    cluster_voxel: float = 0.003      # m, points are clustered as voxel centroids of this size
    cluster_density: int = 5          # DBSCAN min_points (voxels within cluster_eps)
    cluster_min_points: int = 30      # clusters with fewer points are dropped
    # Points no mask holds become objects too (geometric.add_unexplained_clusters), when they lie
    # farther than unexplained_margin from every masked object; not for kind "geometric".
    unexplained_clusters: bool = True
    unexplained_margin: float = 0.01  # m
    # A cluster with at least this share of its points within unexplained_margin + cluster_eps of
    # one mask's object points is the rest of that object (a mask that stopped short), not a new
    # one: it joins that mask (whole objects out of detect; docs/RESULTS.md, "Whole objects").
    unexplained_join_fraction: float = 0.2
    # Clusters within this of one steep plane and wider than the gripper's opening both ways are
    # walls (a bin's sides): obstacles, never targets (geometric.wall_clusters). 0: off.
    wall_thickness: float = 0.01   # m


@dataclass(frozen=True)
class ScreeningConfig:
    enabled: bool = True
    iou_i: float = 0.7                # closing-region points on the target: more than this
    iou_j: float = 0.1                # on any other instance: less than this


@dataclass(frozen=True)
class RuntimeConfig:
    precision: str = "auto"           # auto (bf16 where the hardware has it) | bf16 | fp32 (torch_utils)
    device: str = "auto"              # auto | cpu | cuda
    # Which runtime runs the two networks: onnx (ONNX Runtime, CPU, fp32, on ONNX files derived
    # once from the shipped .pt weights into a cache: mrgpd.onnx_files; no torch to run), or torch
    # (bf16 where the hardware has it, CUDA). docs/RESULTS.md "ONNX Runtime" for the choice.
    backend: str = "onnx"
    threads: int = 2
    # Largest image (pixels of each of colour, depth, instances) read or accepted: checked from the
    # PNG header before decoding (a 2 MB zero-filled PNG can decode to gigabytes). 2^23 holds 4K UHD.
    max_image_pixels: int = 8_388_608


@dataclass(frozen=True)
class OutputConfig:
    """How the moveit and gpd formats name our frames in ROS message headers (mrgpd.formats): the
    TF frame ids of the world frame and of the camera's optical frame."""
    world_frame_id: str = "world"
    camera_frame_id: str = "camera"

    def __post_init__(self) -> None:
        from .formats import check_frame_id  # lazy: mrgpd.formats imports the gripper, which imports this module

        for name in ("world_frame_id", "camera_frame_id"):
            check_frame_id(getattr(self, name), f"output.{name}")


@dataclass(frozen=True)
class TrainSegConfig:
    """How `mrgpd train-seg` optimises (mrgpd.segmentation.train); its flags give only paths and
    the step count."""
    batch: int = 2                    # images per step
    lr: float = 2e-4                  # AdamW's peak learning rate
    weight_decay: float = 1e-4
    warmup: int = 300                 # steps of linear warm-up, then a cosine decay to 10 %
    clip_grad: float = 5.0            # gradient norm clipped to this
    seed: int = 0                     # data order and augmentation (with the step)
    val_scenes: int = 50              # scenes of the --val folders each evaluation uses
    val_every: int = 500              # steps between evaluations
    checkpoint_every: int = 200       # steps between checkpoints (last.pt)
    log_every: int = 10               # steps between log.jsonl lines
    # Progressive resizing: steps before the final `full_size_steps` of the schedule run at
    # `low_res_scale` of the input size (1.0: off; mrgpd.segmentation.train.input_scale_at).
    low_res_scale: float = 1.0
    full_size_steps: int = 0


@dataclass(frozen=True)
class TrainScorerConfig:
    """How `mrgpd train-scorer` optimises (mrgpd.scoring.train); its flags give only paths and
    counts."""
    batch_size: int = 128
    lr: float = 1e-3                  # AdamW, cosine over the epochs
    weight_decay: float = 1e-4
    holdout_every: int = 10           # scenes with index % this == 0 validate, == this // 2 test
    seed: int = 0
    label: str = "registered"         # registered (true geometry at the view's depth scale) | as_placed


@dataclass(frozen=True)
class Config:
    gripper: str = "panda"            # a preset of configs/gripper or a gripper YAML file: planner and simulator
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    candidates: CandidatesConfig = field(default_factory=CandidatesConfig)
    descriptors: DescriptorsConfig = field(default_factory=DescriptorsConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    screening: ScreeningConfig = field(default_factory=ScreeningConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    train_seg: TrainSegConfig = field(default_factory=TrainSegConfig)
    train_scorer: TrainScorerConfig = field(default_factory=TrainScorerConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        """The whole config as YAML (write it with `mrgpd.io.atomic_write_text`)."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


_EXPONENT_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check `value` against the annotated type `tp`, converting int to float where harmless."""
    options = typing.get_args(tp)
    if options and type(None) in options:  # `X | None`: null, or an X
        if value is None:
            return None
        return _coerce(value, next(a for a in options if a is not type(None)), where)
    if set(options) == {str, list}:  # `str | list`: one name, or a list (its entries checked where used)
        if not isinstance(value, (str, list)):
            raise InputError(f"{where}: expected a string or a list, got {value!r}")
        return list(value) if isinstance(value, list) else value
    if tp in (float, "float"):
        if isinstance(value, str) and _EXPONENT_NUMBER.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 reads 1e-4 (no dot) as a string; a user means the number
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp in (int, "int"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp in (bool, "bool"):
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp in (str, "str"):
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    if tp in (list, "list"):
        if not isinstance(value, list):
            raise InputError(f"{where}: expected a list, got {value!r}")
        return list(value)  # the config's own list, not one the caller may change later
    return value


# Keys that were renamed or merged into another: naming the old one is an error that says the new.
_MOVED = {
    "sim.gripper": "gripper",
    "sim.pregrasp_offset": "candidates.approach_distance",
    "candidates.table_distance": "perception.table_distance",
    "candidates.table_min_fraction": "perception.table_min_fraction",
    "segmentation.plane_distance": "perception.table_distance",
}


def _apply(obj: Any, d: dict, source: str, path: str = "") -> Any:
    """A copy of `obj` with its fields set from the mapping `d`; errors read
    '<source>: <dotted key>: <problem>'."""
    where = f"{source}: {path}" if path else source
    if not isinstance(d, dict):
        raise InputError(f"{where}: expected a mapping, got {d!r}")
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in d.items():
        dotted = f"{path}.{key}" if path else str(key)
        if key not in names:
            if dotted in _MOVED:
                raise InputError(f"{source}: '{dotted}' is now '{_MOVED[dotted]}'")
            raise InputError(f"{where}: unknown key '{key}' (known: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _apply(current, value, source, dotted)
        else:
            changes[key] = _coerce(value, hints[key], f"{source}: {dotted}")
    return dataclasses.replace(obj, **changes)


def with_values(cfg: Config, values: dict[str, Any], source: str = "with_values") -> Config:
    """A copy of `cfg` with the dotted keys of `values` set ({"sim.objects": 3,
    "screening.enabled": False}), type-coerced and validated as YAML and --set are: a wrong type,
    value or key is an InputError naming `source` and the key. `cfg` itself is left as it was."""
    nested: dict = {}
    for key, value in values.items():
        parts = str(key).split(".")
        if not all(parts):
            raise InputError(f"{source}: {key!r}: expected a dotted key, e.g. candidates.num_samples")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"{source}: {key}: also given as a value of its own")
        if isinstance(node.get(parts[-1]), dict):
            raise InputError(f"{source}: {key}: also given as a section of keys")
        node[parts[-1]] = value
    changed = _apply(cfg, nested, source)
    validate(changed, source)
    return changed


# Value rules beyond the type: every number finite; these may be negative; these must be > 0;
# these are fractions in [0, 1]. Anything else numeric must be >= 0.
TRAINING_LABELS = ("registered", "as_placed")
BACKENDS = ("torch", "onnx")
_SIGNED = {"azimuth_deg", "table_height"}
_POSITIVE = {
    "camera": {"width", "height", "fx", "fy", "cx", "cy", "near", "far", "depth_scale", "distance", "gamma_shape",
               "gp_scale"},
    "sim": {"time_step", "workspace_size", "hand_speed", "hand_step", "solver_iterations", "pile_box_size",
            "packed_attempts"},
    "perception": {"voxel_size", "normal_radius", "normal_max_nn", "table_distance"},
    "candidates": {"num_samples", "num_orientations", "num_finger_placements", "frame_radius", "axis_radius",
                   "approach_step"},
    "descriptors": {"image_size", "shadow_resolution", "shadow_pixel_deg"},
    "scoring": {"batch_size"},
    "segmentation": {"input_width", "input_height", "max_detections", "rpn_pre_nms_top_n", "rpn_post_nms_top_n",
                     "box_batch_size_per_image", "mask_head_channels", "mask_head_layers", "cluster_eps",
                     "cluster_voxel", "cluster_density", "backbone_depth", "backbone_width", "fpn_channels",
                     "box_head_size"},
    "runtime": {"threads", "max_image_pixels"},
    "train_seg": {"batch", "lr", "val_scenes", "val_every", "checkpoint_every", "log_every", "low_res_scale"},
    "train_scorer": {"batch_size", "lr", "holdout_every"},
}
_FRACTIONS = {"gp_rate", "success_min_gap_frac", "table_min_fraction", "score_thresh", "mask_thresh", "nms_thresh",
              "min_exclusive_fraction", "iou_i", "iou_j", "depth_tolerance",
              "depth_tolerance_calibrated", "low_res_scale", "unexplained_join_fraction", "depth_tolerance_wide"}
# Upper budgets of the keys that size an allocation or a loop, checked before anything is
# allocated (a --set typo of 10**9 orientations would ask for gigabytes). Generous: several times
# the defaults and the published set-ups (GPD, VGN/GIGA, torchvision), never unbounded.
_BUDGETS = {
    "camera": {"width": 4096, "height": 4096},        # px of the simulated camera: 4K UHD fits
    "render": {"texture_size": 1024, "distractors_max": 50},
    "sim": {"objects": MAX_SCENE_OBJECTS, "settle_max_steps": 100_000, "solver_iterations": 1000,
            "packed_attempts": 1000, "success_hold_s": 10.0},
    "perception": {"normal_max_nn": 1000},
    "candidates": {"num_samples": 100_000, "num_orientations": 64, "num_finger_placements": 64,
                   "min_samples_per_object": 100_000, "depth_tolerance_top_k": 1000},
    "descriptors": {"image_size": 128, "shadow_resolution": 32},   # images (C,S,S) per candidate, res^3 cells
    "scoring": {"batch_size": 4096, "cpu_threads": 256},
    "segmentation": {"input_width": 2048, "input_height": 2048, "max_detections": 256,
                     "rpn_pre_nms_top_n": 10_000, "rpn_post_nms_top_n": 10_000, "box_batch_size_per_image": 4096,
                     "rpn_pre_nms_top_n_train": 10_000, "rpn_post_nms_top_n_train": 10_000,
                     "rpn_batch_size_per_image": 4096, "mask_head_channels": 1024, "mask_head_layers": 16,
                     "backbone_depth": 200, "backbone_width": 256, "fpn_channels": 1024, "box_head_size": 4096,
                     "cluster_density": 1000},
    "runtime": {"threads": 256, "max_image_pixels": 2 ** 27},   # 2^27: 16 times 4K UHD
    "train_seg": {"batch": 256, "val_scenes": 100_000},
    "train_scorer": {"batch_size": 4096},
}
# Lower bounds of the positive keys that divide into a count: a z-buffer of 360 / shadow_pixel_deg
# bins a side, a noise grid image / gp_scale, simulation steps of time_step, waypoints of hand_step,
# and steps per waypoint of hand_step / hand_speed.
_FLOORS = {
    "camera": {"gp_scale": 1.0},
    "sim": {"time_step": 1e-4, "hand_step": 1e-4, "hand_speed": 1e-3},
    "descriptors": {"shadow_pixel_deg": 0.1},
}


def validate(cfg: "Config", source: str) -> None:
    """Refuse values that would run but answer wrongly (NaN thresholds, negative voxel sizes or
    sample counts, an empty workspace); errors read '<source>: <section.key>: <problem>'."""
    for section in dataclasses.fields(cfg):
        sub = getattr(cfg, section.name)
        if not dataclasses.is_dataclass(sub):  # a top-level value (gripper), no section
            continue
        for f in dataclasses.fields(sub):
            value, where = getattr(sub, f.name), f"{source}: {section.name}.{f.name}"
            if isinstance(value, list) and f.name.startswith("workspace_"):
                if len(value) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                              and math.isfinite(v) for v in value):
                    raise InputError(f"{where}: expected 3 finite numbers [x, y, z], got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if not math.isfinite(value):
                raise InputError(f"{where}: must be finite, got {value}")
            if f.name in _POSITIVE.get(section.name, ()) and value <= 0:
                raise InputError(f"{where}: must be positive, got {value}")
            if f.name not in _SIGNED and value < 0:
                raise InputError(f"{where}: must not be negative, got {value}")
            if f.name in _FRACTIONS and value > 1:
                raise InputError(f"{where}: must be a fraction in [0, 1], got {value}")
            limit = _BUDGETS.get(section.name, {}).get(f.name)
            if limit is not None and value > limit:
                raise InputError(f"{where}: must be at most {limit} (its budget), got {value}")
            floor = _FLOORS.get(section.name, {}).get(f.name)
            if floor is not None and value < floor:
                raise InputError(f"{where}: must be at least {floor}, got {value}")
    if cfg.camera.near >= cfg.camera.far:
        raise InputError(f"{source}: camera.near {cfg.camera.near} must be below camera.far {cfg.camera.far}")
    if cfg.runtime.backend not in BACKENDS:
        raise InputError(f"{source}: runtime.backend: expected one of {', '.join(BACKENDS)}, "
                         f"got {cfg.runtime.backend!r}")
    if cfg.train_scorer.label not in TRAINING_LABELS:
        raise InputError(f"{source}: train_scorer.label: expected one of {', '.join(TRAINING_LABELS)}, "
                         f"got {cfg.train_scorer.label!r}")
    scales = cfg.perception.depth_scale_range
    if not (isinstance(scales, list) and len(scales) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in scales)
            and 0 < scales[0] <= 1 <= scales[1]):
        raise InputError(f"{source}: perception.depth_scale_range: expected [low, high] with 0 < low <= 1 <= high, "
                         f"got {scales!r}")
    lo, hi = cfg.perception.workspace_min, cfg.perception.workspace_max
    if not all(a < b for a, b in zip(lo, hi)):
        raise InputError(f"{source}: perception.workspace_min {lo} must lie below workspace_max {hi} on every axis")


def parse_override(text: str) -> tuple[list[str], Any]:
    """'a.b=value' to (['a', 'b'], parsed value)."""
    if "=" not in text:
        raise InputError(f"--set {text!r}: expected KEY=VALUE, e.g. candidates.num_samples=200")
    key, raw = text.split("=", 1)
    if not key.strip() or any(not k for k in key.strip().split(".")):
        raise InputError(f"--set {text!r}: expected KEY=VALUE with a dotted key, e.g. candidates.num_samples=200")
    try:
        value = load_yaml(raw, f"--set {key.strip()}") if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key.strip().split("."), value


MAX_CONFIG_BYTES = 1 << 20
PROTOCOLS = ("mrgpd", "giga", "strict")  # each but mrgpd a preset: configs/protocols/NAME.yaml
PROTOCOLS_DIR = Path(__file__).resolve().parent.parent / "configs" / "protocols"


# Bounds of every YAML document read (config files, gripper files, --set values): no anchors or
# aliases (a few hundred bytes of "billion laughs" aliases expand to gigabytes when walked), at
# most this many nodes, nested at most this deep (PyYAML composes recursively).
MAX_YAML_NODES = 20_000  # values in one YAML document: the largest we ship holds ~1,200; pure-Python YAML composes ~15k a second
MAX_YAML_DEPTH = 64


class BoundedLoader(yaml.SafeLoader):
    """yaml.SafeLoader (plain data, no tags that build objects) that refuses anchors and aliases
    and documents over MAX_YAML_NODES nodes or MAX_YAML_DEPTH levels, with an InputError naming
    `source`."""

    def __init__(self, stream, source: str) -> None:
        super().__init__(stream)
        self.source, self.nodes, self.depth = source, 0, 0

    def _refuse(self, problem: str) -> InputError:
        mark = self.peek_event().start_mark
        return InputError(f"{self.source}: {problem} (line {mark.line + 1})")

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent) or getattr(self.peek_event(), "anchor", None) is not None:
            raise self._refuse("YAML anchors and aliases (&name, *name) are not accepted")
        self.nodes += 1
        if self.nodes > MAX_YAML_NODES:
            raise self._refuse(f"more than {MAX_YAML_NODES} YAML values")
        self.depth += 1
        if self.depth > MAX_YAML_DEPTH:
            raise self._refuse(f"YAML nested more than {MAX_YAML_DEPTH} levels deep")
        try:
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1


def load_yaml(text: str | bytes, source: str) -> Any:
    """One YAML document as plain data, through BoundedLoader. yaml.YAMLError where it does not
    parse (the caller names it); InputError naming `source` for what the bounds refuse and for an
    integer over Python's int-string limit (4300 digits)."""
    loader = BoundedLoader(text, source)
    try:
        return loader.get_single_data()
    except (InputError, yaml.YAMLError):
        raise
    except ValueError:  # int('123...') over sys.get_int_max_str_digits()
        raise InputError(f"{source}: a YAML integer of more than {sys.get_int_max_str_digits()} digits") from None
    except RecursionError:
        raise InputError(f"{source}: YAML nested too deeply") from None
    finally:
        loader.dispose()


def read_yaml_file(p: str | Path, what: str = "config file", limit: int = MAX_CONFIG_BYTES) -> dict:
    """The YAML mapping in the file `p` (empty: {}), read as data: a regular file of at most
    `limit` bytes (mrgpd.io.read_bytes_limited: no FIFO, device or folder), through
    BoundedLoader. Anything else is a one-line InputError naming the file."""
    from .io import read_bytes_limited  # lazy: mrgpd.io imports this module (and loads OpenCV)

    p = Path(p)
    data = read_bytes_limited(p, limit, what)
    try:
        d = load_yaml(data, str(p))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise InputError(f"{p}: not valid YAML ({problem}{where})") from None
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise InputError(f"{p}: expected a YAML mapping (key: value lines) in the {what}, got a "
                         f"{'list' if isinstance(d, list) else type(d).__name__}")
    return d


def _read_yaml(p: Path) -> dict:
    """A YAML mapping from a config file (read_yaml_file: bounded, read as data)."""
    return read_yaml_file(p, "config file")


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Defaults, then the protocol preset (configs/protocols/<sim.protocol>.yaml, when the file
    or an override names a protocol other than mrgpd), then the YAML file at `path` (if any),
    then `a.b=value` overrides: what a user sets always wins over the preset. Each source is
    validated as it is applied, so an error names the file or flag at fault."""
    cfg = Config()
    d = _read_yaml(Path(path)) if path else {}
    parsed = [(text, *parse_override(text)) for text in overrides or []]
    protocol = (d.get("sim") or {}).get("protocol", "mrgpd") if isinstance(d.get("sim"), dict) else "mrgpd"
    for _, keys, value in parsed:
        if keys == ["sim", "protocol"]:
            protocol = value
    if protocol not in PROTOCOLS:
        raise InputError(f"sim.protocol: expected one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if protocol != "mrgpd":
        preset = PROTOCOLS_DIR / f"{protocol}.yaml"
        cfg = _apply(cfg, _read_yaml(preset), str(preset))
        validate(cfg, str(preset))
    if path:
        cfg = _apply(cfg, d, str(path))
        validate(cfg, str(path))
    for text, keys, value in parsed:
        source = f"--set {text if text.isprintable() else repr(text)}"  # one line, whatever was typed
        cfg = with_values(cfg, {".".join(keys): value}, source)
    return cfg
