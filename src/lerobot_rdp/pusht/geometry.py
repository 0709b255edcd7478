"""Push-T block geometry, reward and keypoints, computed with gym-pusht's own code.

Why a module of its own: the numbers a policy is trained on (keypoints) and judged by (reward,
success) must be the ones gym-pusht produces at evaluation time, so everything here goes through
``gym_pusht.envs.pusht.PushTEnv``'s static helpers instead of re-deriving the T shape.
"""

from __future__ import annotations

import warnings

import numpy as np

with warnings.catch_warnings():
    # pygame (imported by gym_pusht) warns about pkg_resources on import; it is noise here.
    warnings.filterwarnings("ignore", message=".*pkg_resources.*")
    import pymunk
    from gym_pusht.envs.pusht import PushTEnv, pymunk_to_shapely

#: gym-pusht's goal pose (``PushTEnv._setup``): x, y, angle (rad).
GOAL_POSE = np.array([256.0, 256.0, np.pi / 4])
#: gym-pusht's ``PushTEnv.success_threshold``: success means coverage > 95 %.
SUCCESS_THRESHOLD = 0.95


def make_block(block_pose: np.ndarray) -> tuple[pymunk.Body, list[pymunk.Poly]]:
    """Build gym-pusht's T at ``block_pose`` = (x, y, angle) with ``PushTEnv.add_tee``.

    ``add_tee`` sets the angle before the position, so the body origin lands exactly on (x, y);
    this is the pose gym-pusht reports in its ``state`` observation. (``PushTEnv._set_state``
    sets position first, and pymunk then rotates about the centre of gravity, moving the block.)
    """
    space = pymunk.Space()
    pose = np.asarray(block_pose, dtype=np.float64)
    return PushTEnv.add_tee(space, pose[:2].tolist(), float(pose[2]))


class PushTGeometry:
    """Coverage / reward / success / keypoints of a block pose, as gym-pusht computes them.

    Why a class: the goal polygon is the same for every frame, so it is built once.
    """

    def __init__(self) -> None:
        _, shapes = make_block(np.array([256.0, 300.0, 0.0]))
        goal_body = PushTEnv.get_goal_pose_body(GOAL_POSE)
        self._goal_geom = pymunk_to_shapely(goal_body, shapes)
        self._goal_area = self._goal_geom.area

    def coverage(self, block_pose: np.ndarray) -> float:
        """Fraction of the goal T covered by the block (``PushTEnv._get_coverage``)."""
        body, _ = make_block(block_pose)
        block_geom = pymunk_to_shapely(body, body.shapes)
        return float(self._goal_geom.intersection(block_geom).area / self._goal_area)

    @staticmethod
    def reward_and_success(coverage: float) -> tuple[float, bool]:
        """``PushTEnv.step``: reward = clip(coverage / threshold, 0, 1), success = coverage > threshold."""
        reward = float(np.clip(coverage / SUCCESS_THRESHOLD, 0.0, 1.0))
        return reward, bool(coverage > SUCCESS_THRESHOLD)

    @staticmethod
    def keypoints(block_pose: np.ndarray) -> np.ndarray:
        """The 16 values of gym-pusht's ``environment_state`` for this block pose (float64)."""
        _, shapes = make_block(block_pose)
        return PushTEnv.get_keypoints(shapes).flatten()


def mirror_xy(points: np.ndarray) -> np.ndarray:
    """Reflect workspace points (..., 2) across the goal T's axis, the line x + y = 512.

    Why this line: the goal T (at (256, 256), angle pi/4) is symmetric about it, and so is the square
    workspace (its walls, at 5 and 506, to within a pixel), so the reflection of a demonstration is
    another demonstration of the same task.
    """
    p = np.asarray(points)
    return np.stack([512.0 - p[..., 1], 512.0 - p[..., 0]], axis=-1).astype(p.dtype, copy=False)


def mirror_state(state: np.ndarray) -> np.ndarray:
    """Reflect zarr states (..., 5) = agent x, y, block x, y, angle across the goal T's axis.

    The block's origin lies on its own axis of symmetry, so it reflects like a point; its angle
    becomes pi/2 - angle (a reflection across a line at 3 pi / 4, composed with the T's own mirror
    symmetry), which keeps the goal's pi/4 fixed.
    """
    s = np.asarray(state)
    angle = (np.pi / 2 - s[..., 4:5]).astype(s.dtype, copy=False)
    return np.concatenate([mirror_xy(s[..., 0:2]), mirror_xy(s[..., 2:4]), angle], axis=-1)
