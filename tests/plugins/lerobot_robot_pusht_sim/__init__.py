"""A simulated robot for LeRobot's real-robot CLIs (``lerobot-rollout``, ``lerobot-record``): gym-pusht
behind LeRobot's ``Robot`` API, and a scripted teleoperator for it. Used by ``tests/test_robot_paths.py``
only.

It is a LeRobot third-party robot plugin: with ``tests/plugins`` on ``PYTHONPATH``,
``register_third_party_plugins()`` finds the ``lerobot_robot_pusht_sim`` distribution (the
``.dist-info`` folder next to this package), imports this module, and ``--robot.type=pusht_sim`` works.

The robot is the Push-T agent (a disc that a PD controller drives to a target point, 512x512 px):

* observation: ``x.pos`` / ``y.pos``, the agent's position in px (LeRobot's rollout keeps only the scalar
  features whose names end in ``.pos`` / ``.vel``), plus, with ``--robot.camera=<name>``, a rendered
  ``image_size`` x ``image_size`` RGB frame under that name;
* action: ``x.pos`` / ``y.pos``, the target position in px, clipped to gym-pusht's action space
  [0, 512]^2 (the clipped action is what ``send_action`` returns, as a real robot's safety limits do).
  Each ``send_action`` is one env step (gym-pusht runs at 10 Hz: use ``--fps=10``).

``--teleop.type=pusht_scripted`` is a teleoperator that needs no human: it steers the agent round a
circle (``lerobot-record`` refuses to run without a teleoperator).

With the environment variable ``PUSHT_SIM_LOG=<file>`` set, the robot and the teleoperator append one
JSON line per event to that file (connect, observation, action received and applied, teleop action,
disconnect), and so does a probe installed on ``lerobot_rdp.RollingDiffusionPolicy`` (``reset``,
``select_action``, ``predict_action_chunk``, and every denoiser network evaluation), all in call order.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import wraps
from types import SimpleNamespace

import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import gymnasium as gym
import numpy as np
from lerobot.robots import Robot, RobotConfig
from lerobot.teleoperators import Teleoperator, TeleoperatorConfig
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

MOTORS = ("x.pos", "y.pos")
LOW, HIGH = 0.0, 512.0  # gym-pusht's action space, per axis
LOG_ENV = "PUSHT_SIM_LOG"


# ------------------------------------------------------------------------------------ event log
def log_event(event: str, **fields) -> None:
    """Append ``{"ev": event, **fields}`` to $PUSHT_SIM_LOG (no-op when unset)."""
    path = os.environ.get(LOG_ENV)
    if path:
        with open(path, "a") as f:
            f.write(json.dumps({"ev": event, **fields}) + "\n")


def _install_policy_probe() -> None:
    """Log RollingDiffusionPolicy's inference calls and network evaluations into the event log."""
    from lerobot_rdp import RollingDiffusionPolicy
    from lerobot_rdp.denoiser import RollingTransformerDenoiser

    if getattr(RollingDiffusionPolicy, "_pusht_sim_probe", False):
        return

    def probe(cls, name: str, event: str) -> None:
        original = getattr(cls, name)

        @wraps(original)
        def wrapper(self, *args, **kwargs):
            log_event(event)
            return original(self, *args, **kwargs)

        setattr(cls, name, wrapper)

    probe(RollingDiffusionPolicy, "reset", "policy_reset")
    probe(RollingDiffusionPolicy, "select_action", "select_action")
    probe(RollingDiffusionPolicy, "predict_action_chunk", "predict_action_chunk")
    probe(RollingTransformerDenoiser, "forward", "nfe")
    RollingDiffusionPolicy._pusht_sim_probe = True


if os.environ.get(LOG_ENV):
    _install_policy_probe()


# ----------------------------------------------------------------------------------------- robot
@RobotConfig.register_subclass("pusht_sim")
@dataclass(kw_only=True)
class PushTSimConfig(RobotConfig):
    # Name of the simulated camera (its frames become ``observation.images.<camera>``); None: no camera.
    camera: str | None = None
    # Side of the square camera frame, in px (gym-pusht's observation_width / observation_height).
    image_size: int = 96
    # Seed of the env's first reset (the T block's and the agent's start poses).
    seed: int = 0


class PushTSim(Robot):
    """gym-pusht's ``PushT-v0`` as a LeRobot robot; connect creates and resets the env."""

    config_class = PushTSimConfig
    name = "pusht_sim"

    def __init__(self, config: PushTSimConfig):
        super().__init__(config)
        self.config = config
        self.env: gym.Env | None = None
        self._obs = None
        # LeRobot's CLIs size their image writers with len(robot.cameras).
        self.cameras = {} if config.camera is None else {
            config.camera: SimpleNamespace(width=config.image_size, height=config.image_size, fps=10)
        }

    # ----------------------------------------------------------------------------- features
    @property
    def observation_features(self) -> dict:
        features: dict = dict.fromkeys(MOTORS, float)
        if self.config.camera is not None:
            features[self.config.camera] = (self.config.image_size, self.config.image_size, 3)
        return features

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(MOTORS, float)

    # --------------------------------------------------------------------------- lifecycle
    @property
    def is_connected(self) -> bool:
        return self.env is not None

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected.")
        obs_type = "state" if self.config.camera is None else "pixels_agent_pos"
        self.env = gym.make("gym_pusht/PushT-v0", obs_type=obs_type, render_mode="rgb_array",
                            observation_width=self.config.image_size,
                            observation_height=self.config.image_size)
        self._obs, _ = self.env.reset(seed=self.config.seed)
        if calibrate and not self.is_calibrated:
            self.calibrate()
        self.configure()
        log_event("connect", camera=self.config.camera)

    @property
    def is_calibrated(self) -> bool:
        return True  # a simulator has nothing to calibrate

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        self.env.close()
        self.env = None
        log_event("disconnect")

    # ------------------------------------------------------------------------------------ I/O
    def _agent_pos(self) -> np.ndarray:
        return np.asarray(self._obs if self.config.camera is None else self._obs["agent_pos"])[:2]

    def get_observation(self) -> dict:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        x, y = (float(v) for v in self._agent_pos())
        obs = {"x.pos": x, "y.pos": y}
        if self.config.camera is not None:
            obs[self.config.camera] = self._obs["pixels"].copy()
        log_event("obs", state=[x, y])
        return obs

    def send_action(self, action: dict) -> dict:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        missing = [k for k in MOTORS if k not in action]
        if missing:
            raise KeyError(f"{self.name} needs action keys {list(MOTORS)}; {missing} missing from {action}")
        received = [float(action[k]) for k in MOTORS]
        target = np.clip(np.nan_to_num(np.array(received), nan=256.0), LOW, HIGH)
        self._obs, _, terminated, truncated, _ = self.env.step(target.astype(np.float32))
        log_event("act", received=received, applied=target.tolist())
        if terminated or truncated:  # the T was pushed home (or 300 steps passed): put it back
            self._obs, _ = self.env.reset()
            log_event("env_reset", terminated=bool(terminated))
        return dict(zip(MOTORS, target.tolist(), strict=True))


# ------------------------------------------------------------------------------------ teleoperator
@TeleoperatorConfig.register_subclass("pusht_scripted")
@dataclass(kw_only=True)
class PushTScriptedConfig(TeleoperatorConfig):
    # The circle the target point goes round, in px, and the angle it advances per get_action (rad).
    center_x: float = 256.0
    center_y: float = 256.0
    radius: float = 100.0
    step_rad: float = 0.2


class PushTScripted(Teleoperator):
    """A "leader arm" that replays a circle: one point further round per ``get_action``."""

    config_class = PushTScriptedConfig
    name = "pusht_scripted"

    def __init__(self, config: PushTScriptedConfig):
        super().__init__(config)
        self.config = config
        self._connected = False
        self._step = 0

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(MOTORS, float)

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self._connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_action(self) -> dict:
        if not self._connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        angle = self._step * self.config.step_rad
        self._step += 1
        action = {"x.pos": self.config.center_x + self.config.radius * float(np.cos(angle)),
                  "y.pos": self.config.center_y + self.config.radius * float(np.sin(angle))}
        log_event("teleop", action=[action[k] for k in MOTORS])
        return action

    def send_feedback(self, feedback: dict) -> None:
        pass

    def disconnect(self) -> None:
        self._connected = False
