"""Drive a trained checkpoint in gym-pusht one step at a time, the way lerobot-eval does.

lerobot-eval ends every episode at 300 steps and resets the policy; the long-rollout benchmark and the
rollout picture need to go on for longer and look inside the window, so they step the env here with
the same observation conversion (`preprocess_observation`) and the checkpoint's own processors.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import gymnasium as gym
import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import PolicyProcessorPipeline
from tqdm import trange

from lerobot_rdp import RollingDiffusionPolicy


@dataclass
class LoadedPolicy:
    policy: RollingDiffusionPolicy
    preprocessor: PolicyProcessorPipeline
    postprocessor: PolicyProcessorPipeline

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> LoadedPolicy:
        policy = RollingDiffusionPolicy.from_pretrained(path).eval()
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
        return cls(policy, pre, post)

    def unnormalize(self, actions: torch.Tensor) -> torch.Tensor:
        """Normalised actions of any leading shape ``(..., A)`` to env units."""
        flat = actions.reshape(-1, actions.shape[-1])
        return self.postprocessor(flat).reshape(actions.shape)


def make_pusht_env(policy: RollingDiffusionPolicy, max_episode_steps: int | None = 300) -> gym.Env:
    """gym-pusht with the observation type the policy was trained on."""
    obs_type = "pixels_agent_pos" if policy.config.image_features else "environment_state_agent_pos"
    return gym.make("gym_pusht/PushT-v0", obs_type=obs_type, render_mode="rgb_array",
                    max_episode_steps=max_episode_steps)


def policy_step(loaded: LoadedPolicy, observation: dict) -> np.ndarray:
    """One gym observation in, one env action out (batch of one)."""
    batched = {k: np.asarray(v)[None] for k, v in observation.items()}
    obs = preprocess_observation(batched)
    obs["task"] = [""]
    with torch.inference_mode():
        action = loaded.policy.select_action(loaded.preprocessor(obs))
        action = loaded.postprocessor(action)
    return action[0].numpy()


def long_rollout(policy_path: str, steps: int, episode_steps: int, seed: int) -> dict:
    """Roll out ``steps`` steps; return per-step actions, predictions and episode statistics."""
    torch.manual_seed(seed)
    loaded = LoadedPolicy.from_checkpoint(policy_path)
    env = make_pusht_env(loaded.policy, max_episode_steps=episode_steps)
    obs, _ = env.reset(seed=seed)
    loaded.policy.reset()
    low, high = env.action_space.low, env.action_space.high
    actions, predictions, episodes, max_reward, ep_len = [], [], [], 0.0, 0
    for _ in trange(steps, desc="long rollout"):
        action = policy_step(loaded, obs)
        actions.append(action)
        predictions.append(loaded.unnormalize(loaded.policy.last_prediction[0]).numpy())
        obs, reward, terminated, truncated, _ = env.step(np.clip(action, low, high))
        max_reward, ep_len = max(max_reward, float(reward)), ep_len + 1
        if terminated or truncated:
            episodes.append({"steps": ep_len, "max_reward": max_reward, "success": bool(terminated)})
            obs, _ = env.reset()  # the env only: the policy's window keeps rolling
            max_reward, ep_len = 0.0, 0
    env.close()
    return {"actions": np.stack(actions), "predictions": np.stack(predictions), "episodes": episodes,
            "low": low, "high": high}


def window_gaps(actions: np.ndarray, predictions: np.ndarray) -> np.ndarray:
    """``gap[t, k] = |prediction_t[k] - action_{t+k}|`` (L2, env units); NaN past the end."""
    steps, horizon = predictions.shape[:2]
    gaps = np.full((steps, horizon), np.nan)
    for k in range(horizon):
        gaps[: steps - k, k] = np.linalg.norm(predictions[: steps - k, k] - actions[k:], axis=-1)
    return gaps
