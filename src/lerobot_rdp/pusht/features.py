"""The Push-T dataset's features: names, dtypes and shapes of the Hub's ``lerobot/pusht``.

Pure Python on purpose: the importer (physics, zarr) and the synthetic test data both build on it, and
writing test data must not need either.
"""

from __future__ import annotations

FPS = 10
TASK = "Push the T-shaped block onto the T-shaped target."
VARIANTS = ("image", "keypoints")
IMAGE_SHAPE = (96, 96, 3)  # H, W, C as stored
N_KEYPOINT_VALUES = 16  # gym-pusht's environment_state: 8 block keypoints (x, y)
_MOTORS = {"motors": ["motor_0", "motor_1"]}


def build_features(variant: str, video: bool = False) -> dict[str, dict]:
    """LeRobot feature spec; names/dtypes/shapes follow the Hub's lerobot/pusht ``info.json``."""
    features: dict[str, dict] = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": _MOTORS},
        "action": {"dtype": "float32", "shape": (2,), "names": _MOTORS},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if variant == "image":
        features["observation.image"] = {
            "dtype": "video" if video else "image",
            "shape": IMAGE_SHAPE,
            "names": ["height", "width", "channel"],
        }
    elif variant == "keypoints":
        names = [f"{axis}{k}" for k in range(N_KEYPOINT_VALUES // 2) for axis in ("x", "y")]
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (N_KEYPOINT_VALUES,),
            "names": names,
        }
    else:
        raise ValueError(f"Unknown variant {variant!r}; use --variant=image or --variant=keypoints.")
    return features
