"""Grasp candidates, as GPD's candidate/ folder: sampling, local frames, hand search,
collision (python-fcl), the antipodal test, and tolerance of the depth camera's range error."""
from .antipodal import AntipodalResult, antipodal_test
from .collision import SceneCollider, hand_boxes
from .generate import (CandidateInput, CandidateSampler, SceneGeometry, generate_candidates, prepare_candidates,
                       scene_candidates, scene_geometry, search_candidates, seeded_scene_geometry)
from .depth_tolerance import depth_tolerant, tolerant_among_best
from .hand_search import HandSearchResult, hand_search
from .local_frame import LocalFrames, local_frames
from .sampling import find_table_plane, sample_indices

__all__ = ["AntipodalResult", "antipodal_test", "SceneCollider", "hand_boxes", "CandidateInput", "CandidateSampler",
           "generate_candidates", "prepare_candidates", "search_candidates", "scene_candidates",
           "scene_geometry", "seeded_scene_geometry", "SceneGeometry", "depth_tolerant", "tolerant_among_best",
           "HandSearchResult", "hand_search",
           "LocalFrames", "local_frames", "find_table_plane", "sample_indices"]
