"""The synthetic scene: a calibrated stereo rig, a marked suture under known strain and motion, rendered
geometrically exactly, plus chessboard captures through the same cameras. The demo, the tests and the benchmarks
use it as ground truth. Frames and units: ``docs/conventions.md``."""

from .camera import Camera, SyntheticRig, invert_pose, transform
from .chessboard import chessboard_corners_mm, chessboard_poses, render_chessboard, render_chessboard_pair
from .conditions import CONDITION_NAMES, condition_scenario
from .look import Look
from .render import FrameTruth, RenderedFrame, frame_truth, render_frame, render_view
from .scene import PRESET_NAMES, Occluder, Scenario, SutureSpec, preset, trapezoid_profile
from .writer import write_scenario

__all__ = [
    "CONDITION_NAMES", "condition_scenario", "Look",
    "Camera", "SyntheticRig", "invert_pose", "transform",
    "chessboard_corners_mm", "chessboard_poses", "render_chessboard", "render_chessboard_pair",
    "FrameTruth", "RenderedFrame", "frame_truth", "render_frame", "render_view",
    "PRESET_NAMES", "Occluder", "Scenario", "SutureSpec", "preset", "trapezoid_profile",
    "write_scenario",
]
