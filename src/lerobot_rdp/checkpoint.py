"""Clear errors for `RollingDiffusionPolicy.from_pretrained` on checkpoints it cannot load.

LeRobot 0.6.1's `PreTrainedPolicy.from_pretrained` gives unhelpful errors in three cases:

* another policy type's checkpoint (config.json ``"type": "diffusion"``): LeRobot parses it as that
  type's config and the policy then fails with ``AttributeError: 'DiffusionConfig' object has no
  attribute 'dim_model'`` (or a draccus ``DecodingError`` listing our fields);
* a config.json with a field this version does not know (written by a newer plugin, or hand-edited):
  draccus refuses it (``DecodingError: The fields `x` are not valid for RollingDiffusionConfig``)
  without naming the file. Unknown fields are *not* dropped: a field from a newer version may change
  what the network computes, so silently ignoring it could give wrong actions. A field that is
  *missing* (an older checkpoint) takes its default and loads;
* a truncated/corrupt model.safetensors: ``SafetensorError: Error while deserializing header: ...``
  without the file's name.

`load_checked` wraps the parent's loader and re-raises these as ``ValueError`` naming the checkpoint
and file, with the original error chained. Everything else is LeRobot's code path unchanged.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from draccus.utils import DecodingError
from huggingface_hub.constants import CONFIG_NAME, SAFETENSORS_SINGLE_FILE
from lerobot.configs import PreTrainedConfig
from safetensors import SafetensorError

from .configuration_rolling_diffusion import RollingDiffusionConfig

POLICY_TYPE = "rolling_diffusion"
# The keyword arguments of PreTrainedConfig.from_pretrained (the rest go to the policy's __init__).
_HUB_KWARGS = ("force_download", "resume_download", "proxies", "token", "cache_dir", "local_files_only",
               "revision")


def _wrong_type(where: str, policy_type: Any) -> ValueError:
    return ValueError(
        f"{where} is a {policy_type!r} checkpoint, not a {POLICY_TYPE!r} one: RollingDiffusionPolicy "
        f"cannot load it. Load it with its own policy class (or lerobot.policies.factory.make_policy / "
        f"--policy.path, which pick the class from the config's 'type')."
    )


def load_config(pretrained_name_or_path: str | Path, **kwargs: Any) -> RollingDiffusionConfig:
    """``PreTrainedConfig.from_pretrained`` with the type checked and decoding errors explained."""
    path = Path(pretrained_name_or_path)
    where = f"'{path / CONFIG_NAME}'" if path.is_dir() else f"{CONFIG_NAME} of '{pretrained_name_or_path}'"
    if path.is_dir() and (path / CONFIG_NAME).is_file():
        try:
            policy_type = json.loads((path / CONFIG_NAME).read_text()).get("type")
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as e:
            raise ValueError(f"{where} is not a valid JSON object: {e}") from e
        if policy_type != POLICY_TYPE:
            raise _wrong_type(where, policy_type)
    hub_kwargs = {k: kwargs[k] for k in _HUB_KWARGS if k in kwargs}
    try:
        config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub_kwargs)
    except DecodingError as e:
        raise ValueError(
            f"Cannot read {where}: {e}. A field this version of lerobot_policy_rdp does not know usually "
            "means the checkpoint was written by a newer version: upgrade lerobot_policy_rdp, or remove "
            "the field from config.json if you know it does not matter."
        ) from e
    if not isinstance(config, RollingDiffusionConfig):
        raise _wrong_type(where, getattr(config, "type", type(config).__name__))
    return config


def load_checked(parent_from_pretrained, pretrained_name_or_path: str | Path, *,
                 config: PreTrainedConfig | None = None, **kwargs: Any):
    """Run LeRobot's ``from_pretrained`` (``parent_from_pretrained``) with the checks above."""
    if config is None:
        config = load_config(pretrained_name_or_path, **kwargs)
    elif not isinstance(config, RollingDiffusionConfig):
        raise _wrong_type("The `config` passed to from_pretrained", getattr(config, "type", type(config)))
    try:
        return parent_from_pretrained(pretrained_name_or_path, config=config, **kwargs)
    except SafetensorError as e:
        where = (os.path.join(pretrained_name_or_path, SAFETENSORS_SINGLE_FILE)
                 if os.path.isdir(pretrained_name_or_path)
                 else f"{SAFETENSORS_SINGLE_FILE} of '{pretrained_name_or_path}'")
        raise ValueError(
            f"Cannot read the weights '{where}': {e}. The file is truncated or corrupt (an interrupted "
            "download or copy?): download it again (force_download=True) or re-save the checkpoint."
        ) from e
