"""LeRobot finds the plugin the way its scripts do: through register_third_party_plugins()."""

from __future__ import annotations

import subprocess
import sys
import textwrap

PROBE = textwrap.dedent(
    """
    import sys
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    assert "lerobot_rdp" not in sys.modules
    assert "rolling_diffusion" not in PreTrainedConfig.get_known_choices()
    register_third_party_plugins()
    assert "rolling_diffusion" in PreTrainedConfig.get_known_choices()

    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors

    cls = get_policy_class("rolling_diffusion")
    assert cls.__name__ == "RollingDiffusionPolicy", cls
    cfg = make_policy_config(
        "rolling_diffusion",
        device="cpu",
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (2,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )
    pre, post = make_pre_post_processors(cfg, dataset_stats=None)
    policy = cls(cfg, dataset_stats=None, dataset_meta=None)
    print("OK", type(cfg).__name__, type(pre).__name__, sum(p.numel() for p in policy.parameters()))
    """
)


def test_register_third_party_plugins_finds_the_policy():
    proc = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("OK RollingDiffusionConfig DataProcessorPipeline"), proc.stdout


def test_init_annotates_the_config_class_itself():
    """LeRobot's own policy tests check ``issubclass`` against this annotation, so it may not be a string."""
    import inspect

    from lerobot_rdp import RollingDiffusionConfig, RollingDiffusionPolicy

    annotation = inspect.signature(RollingDiffusionPolicy.__init__).parameters["config"].annotation
    assert annotation is RollingDiffusionConfig
    assert RollingDiffusionPolicy.config_class is RollingDiffusionConfig
