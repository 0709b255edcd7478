"""Bad input gets a clear error, never a silent wrong result."""

from __future__ import annotations

import pytest
import torch
from conftest import ACTION_FEATURES, image_features, keypoint_obs, small_config
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_rdp import RollingDiffusionPolicy


@pytest.mark.parametrize(
    "overrides,match",
    [
        ({"num_inference_steps": 0}, "num_inference_steps"),
        ({"num_init_steps": 0}, "num_init_steps"),
        ({"horizon": 4, "n_action_steps": 8}, "cannot exceed the window"),
        ({"p_init": 1.5}, "p_init"),
        ({"p_init": -0.1}, "p_init"),
        ({"dropout": 1.0}, "dropout"),
        ({"dropout": float("nan")}, "dropout"),
        ({"observation_noise_std": -0.1}, "observation_noise_std"),
        ({"observation_noise_std": float("inf")}, "observation_noise_std"),
        ({"prediction_type": "epsilon"}, "alpha\\(1\\) = 0"),
        ({"noise_schedule": "linear"}, "noise_schedule"),
        ({"noise_shift": 0.0}, "noise_shift"),
        ({"training_times": "discrete"}, "training_times"),
        ({"noise_shift": float("nan")}, "noise_shift"),
        ({"min_snr_gamma": 0.0}, "min_snr_gamma"),
        ({"min_snr_gamma": float("inf")}, "min_snr_gamma"),
        ({"scheduler_name": "linear"}, "scheduler_name"),
        ({"scheduler_decay_steps": -1, "scheduler_name": "constant"}, "scheduler_decay_steps"),
        ({"scheduler_decay_steps": 100, "scheduler_name": "cosine"}, "already decays"),
        ({"optimizer_name": "sgd"}, "optimizer_name"),
        ({"optimizer_weight_decay": -1e-3}, "optimizer_weight_decay"),
        ({"optimizer_weight_decay": float("nan")}, "optimizer_weight_decay"),
        ({"pretrained_backbone_weights": "ResNet18_Weights.IMAGENET1K_V1"}, "use_group_norm"),
    ],
)
def test_bad_config_values(overrides, match):
    with pytest.raises(ValueError, match=match):
        small_config(**overrides)


def test_bad_features():
    with pytest.raises(ValueError, match="'action' output feature"):
        RollingDiffusionPolicy(small_config(output_features={}))
    with pytest.raises(ValueError, match="at least one observation"):
        RollingDiffusionPolicy(small_config(input_features={}))
    with pytest.raises(ValueError, match="reads the robot state from 'observation.state'"):
        RollingDiffusionPolicy(small_config(inputs={"observation.joints": PolicyFeature(FeatureType.STATE,
                                                                                        (3,))}))
    with pytest.raises(ValueError, match="channel-first RGB"):
        RollingDiffusionPolicy(small_config(inputs={"observation.image": PolicyFeature(FeatureType.VISUAL,
                                                                                       (96, 96, 3))}))
    with pytest.raises(ValueError, match="does not fit"):
        RollingDiffusionPolicy(small_config(inputs={"observation.image": PolicyFeature(FeatureType.VISUAL,
                                                                                       (3, 64, 64))}))
    assert ACTION_FEATURES  # the default features build fine
    RollingDiffusionPolicy(small_config())


def test_missing_and_misshaped_observations():
    policy = RollingDiffusionPolicy(small_config()).eval()
    obs = keypoint_obs(2)
    with pytest.raises(KeyError, match="observation.environment_state' is missing"):
        policy.select_action({"observation.state": obs["observation.state"]})
    with pytest.raises(ValueError, match="expected \\(B, ...\\) with ... = \\(16,\\)"):
        policy.select_action({**obs, "observation.environment_state": torch.zeros(2, 9)})


def test_channel_last_image_is_named():
    policy = RollingDiffusionPolicy(small_config(inputs=image_features(),
                                                 spatial_softmax_num_keypoints=8)).eval()
    with pytest.raises(ValueError, match="channel-last"):
        policy.select_action({"observation.image": torch.rand(1, 96, 96, 3),
                              "observation.state": torch.rand(1, 2)})


def test_nonfinite_observation_raises_by_default():
    policy = RollingDiffusionPolicy(small_config()).eval()
    obs = keypoint_obs(3)
    policy.select_action(obs)
    obs["observation.state"][1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"Non-finite .* environment\(s\) \[1\]"):
        policy.select_action(obs)


def test_nonfinite_observation_hold_repeats_last_action():
    policy = RollingDiffusionPolicy(small_config(on_nonfinite_observation="hold")).eval()
    obs = keypoint_obs(3)
    first = policy.select_action(obs)
    window = policy.state.window.clone()
    bad = {k: v.clone() for k, v in obs.items()}
    bad["observation.environment_state"][2, 3] = float("inf")
    second = policy.select_action(bad)
    assert torch.equal(second[2], first[2])  # held
    assert torch.equal(policy.state.window[2], window[2])  # its window did not move
    assert not torch.equal(second[0], first[0])  # the others went on
    assert torch.isfinite(second).all()


def test_hold_is_impossible_on_the_first_call():
    policy = RollingDiffusionPolicy(small_config(on_nonfinite_observation="hold")).eval()
    obs = keypoint_obs(1)
    obs["observation.state"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="no action to hold"):
        policy.select_action(obs)


def test_batch_size_change_without_reset():
    policy = RollingDiffusionPolicy(small_config()).eval()
    policy.select_action(keypoint_obs(2))
    with pytest.raises(RuntimeError, match="Call policy.reset"):
        policy.select_action(keypoint_obs(3))
    policy.reset()
    assert policy.select_action(keypoint_obs(3)).shape == (3, 2)


def test_select_action_before_any_reset_works():
    # The constructor resets; from_pretrained goes through it too.
    policy = RollingDiffusionPolicy(small_config()).eval()
    assert torch.isfinite(policy.select_action(keypoint_obs(1))).all()


def test_every_config_field_is_documented():
    """The config's Args block names each of its own fields (those of PreTrainedConfig are LeRobot's)."""
    import dataclasses
    import re

    from lerobot.configs import PreTrainedConfig

    from lerobot_rdp import RollingDiffusionConfig

    args = RollingDiffusionConfig.__doc__.split("Args:", 1)[1]
    documented = {name for entry in re.findall(r"^ {8}(\w[\w, \n]*?):", args, re.M)
                  for name in re.split(r"[,\s]+", entry) if name}
    base = {f.name for f in dataclasses.fields(PreTrainedConfig)}
    own = {f.name for f in dataclasses.fields(RollingDiffusionConfig)} - base
    assert own - documented == set()
    assert documented - own <= base  # no name of a field that does not exist
