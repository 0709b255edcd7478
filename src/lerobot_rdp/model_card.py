"""The Hub model card (README.md) of a rolling_diffusion checkpoint.

LeRobot's generic template does not know this policy type (it has no description, no install step for
the plugin and the wrong evaluation command), so the card is built here, keeping LeRobot's card
metadata (`ModelCardData`: license, library_name, pipeline_tag, tags, datasets). It states the
checkpoint's own facts only: its config, its training run and its dataset, all read from the configs.
LeRobot 0.6.1's `push_model_to_hub` asks `policy.generate_model_card(...)` for it; LeRobot main's
`publish_trained_model` calls a module-level `generate_model_card`, which `lerobot_compat` routes here
for this policy type.

Rendering needs no network. LeRobot's own `generate_model_card` ends with `card.validate()`, which
POSTs the card to https://huggingface.co/api/validate-yaml; that fails offline, and the Hub checks
the metadata again on upload anyway, so `validate_card_offline` checks what can be checked locally:
the YAML header parses back and carries the metadata LeRobot sets.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from huggingface_hub import ModelCard, ModelCardData

from .lerobot_compat import build_card_context

if TYPE_CHECKING:
    from lerobot.configs.train import TrainPipelineConfig

    from .configuration_rolling_diffusion import RollingDiffusionConfig

INSTALL_COMMAND = """\
# lerobot_policy_rdp is not on PyPI yet: install it from a clone of its repository
git clone <lerobot_rdp repository URL> lerobot_rdp && pip install ./lerobot_rdp
# once published: pip install lerobot_policy_rdp"""
REQUIRED_METADATA = ("license", "library_name", "pipeline_tag", "tags")

TEMPLATE = """\
---
# For reference on model card metadata, see the spec: https://github.com/huggingface/hub-docs/blob/main/modelcard.md?plain=1
# prettier-ignore
{{ card_data }}
---

# Rolling Diffusion Policy{% if policy_repo_id %} `{{ policy_repo_id }}`{% endif %}

This is a **Rolling Diffusion Policy** (RDP, `rolling_diffusion`) trained with
[LeRobot](https://github.com/huggingface/lerobot) through the `lerobot_policy_rdp` plugin.

RDP is a diffusion policy that keeps a **rolling window** of the next W = {{ rdp.horizon }} actions,
each at its own noise level (per-token diffusion time `tau_w = (w + t) / W`). Every control step runs
S = {{ rdp.num_inference_steps }} network evaluation(s) on the window, emits the now clean first action and
appends fresh noise at the far end: **{{ "one network evaluation" if rdp.num_inference_steps == 1 else rdp.num_inference_steps ~ " network evaluations" }} per action**
instead of a full denoising chain per action chunk. The first call after `reset()` runs an init phase of
K_init = {{ rdp.num_init_steps }} evaluations that turns pure noise into a rolling window.

## Install

The policy type is provided by a LeRobot plugin; LeRobot discovers it by its distribution name, no
extra flag needed:

```bash
{{ install_command }}
```

Requires Python >= 3.12 and `lerobot` 0.6.x{% if training %} (trained with LeRobot {{ training.lerobot_version }}){% endif %}.

## Evaluate

```bash
lerobot-eval \\
  --policy.path={{ policy_repo_id | default("<hf_user>/<policy_repo_id>", true) }} \\
  --env.type={{ env.type | default("<env>", true) }} \\{% if env.obs_type %}
  --env.obs_type={{ env.obs_type }} \\{% endif %}
  --eval.n_episodes=50 \\
  --eval.batch_size=10 \\{% if env.type == "pusht" %}
  --eval.use_async_envs=false \\{% endif %}
  --policy.device=cuda
```
{% if not env.type %}
`<env>`: the environment this policy was trained for (its training run named none).
{% endif %}{% if env.type == "pusht" %}
`--eval.use_async_envs=false` is needed with LeRobot 0.6.1 (its async gym-pusht envs fail with
`NamespaceNotFound: gym_pusht`).
{% endif %}In Python:

```python
import lerobot_rdp  # registers the policy type
from lerobot_rdp import RollingDiffusionPolicy

policy = RollingDiffusionPolicy.from_pretrained("{{ policy_repo_id | default("<hf_user>/<policy_repo_id>", true) }}")
policy.reset()  # on every env.reset()
action = policy.select_action(batch)  # one action per call (S network evaluations)
```

## Deploy without PyTorch

```bash
lerobot-rdp-export --policy.path={{ policy_repo_id | default("<hf_user>/<policy_repo_id>", true) }} --output_dir=rdp_onnx
pip install ./lerobot_rdp/runtime   # on the robot computer: numpy and onnxruntime, no torch, no LeRobot
```

```python
import lerobot_rdp_runtime

runner = lerobot_rdp_runtime.load("rdp_onnx", threads=1)
runner.reset()                               # on every env.reset()
action = runner.select_action(observation)   # raw observations in, the action in env units out
```

## Train your own

```bash
lerobot-train \\
  --policy.type=rolling_diffusion \\
  --dataset.repo_id={{ dataset_repo_id | default("<hf_user>/<dataset>", true) }} \\
  --policy.horizon={{ rdp.horizon }} \\
  --policy.num_inference_steps={{ rdp.num_inference_steps }} \\
  --policy.num_init_steps={{ rdp.num_init_steps }} \\
  --output_dir=outputs/train/rdp \\
  --policy.device=cuda \\
  --policy.repo_id=${HF_USER}/<policy_repo_id>
```

{% if evaluation %}## Evaluation

`lerobot-eval` of this checkpoint (`eval_info.json` saved beside it): **{{ "%.3f" | format(evaluation.avg_max_reward) }}**
avg_max_reward and **{{ "%.1f" | format(evaluation.pc_success) }} %** success over {{ evaluation.n_episodes }} episodes.

{% endif %}## Configuration

| Setting | Value |
| --- | --- |
| Window / horizon W | {{ rdp.horizon }} |
| Network evaluations per action S (`num_inference_steps`) | {{ rdp.num_inference_steps }} |
| Init-phase evaluations K_init (`num_init_steps`) | {{ rdp.num_init_steps }} |
| Init-sample fraction in training `p_init` | {{ rdp.p_init }} |
| Prediction type | `{{ rdp.prediction_type }}` |
| Noise schedule | `{{ rdp.noise_schedule }}`{% if rdp.noise_shift != 1.0 %}, SNR shifted by {{ rdp.noise_shift }}{% endif %} |
| Observation steps | {{ rdp.n_obs_steps }} |
| Actions per `predict_action_chunk` | {{ rdp.n_action_steps }} |
| Denoiser | transformer, dim {{ rdp.dim_model }}, {{ rdp.n_layers }} layers, {{ rdp.n_heads }} heads, {{ rdp.feedforward_activation }}{% if rdp.global_cond %}, every action token also given all observation frames (`global_cond`){% endif %}{% if rdp.adaln_zero %}, every layer scaled, shifted and gated by the time and all frames (`adaln_zero`){% endif %} |
| Weights | {% if rdp.use_ema %}exponential moving average of the training weights (power {{ rdp.ema_power }}, max decay {{ rdp.ema_max_decay }}){% else %}the training weights (no EMA){% endif %} |
| (time, noise) draws per window in training | {{ rdp.num_noise_draws }} |
| Learning rate ({{ rdp.scheduler_name }} after {{ rdp.scheduler_warmup_steps }} warm-up steps{% if rdp.scheduler_decay_steps %}, then linear to zero over the last {{ rdp.scheduler_decay_steps }}{% endif %}) | {{ rdp.optimizer_lr }} |
{% if rdp.training_threads %}| Torch threads in training (`training_threads`) | {{ rdp.training_threads }} |
{% endif %}{% if rdp.image %}| Vision backbone | {{ rdp.vision_backbone }}{% if rdp.use_group_norm %} (GroupNorm){% endif %} |
{% endif %}{% if rdp.num_parameters %}| Parameters | {{ "{:,}".format(rdp.num_parameters) }} |
{% endif %}
`docs/usage.md` of the plugin says what each setting changes from Diffusion Policy's recipe, and why.

`S` and `K_init` can be changed after training without retraining:
`policy.set_inference_steps(S, K_init)` or `--policy.num_inference_steps=...` at evaluation time.
{% if input_features or output_features %}
## Inputs & Outputs
{% if input_features %}
| Input | Type | Shape |
| --- | --- | --- |
{% for name, feature in input_features.items() %}| `{{ name }}` | {{ feature.type.value }} | `{{ feature.shape }}` |
{% endfor %}{% endif %}{% if output_features %}
| Output | Type | Shape |
| --- | --- | --- |
{% for name, feature in output_features.items() %}| `{{ name }}` | {{ feature.type.value }} | `{{ feature.shape }}` |
{% endfor %}{% endif %}{% endif %}
{% if dataset %}
## Training dataset

- **Repository:** [{{ dataset.repo_id }}](https://huggingface.co/datasets/{{ dataset.repo_id }})
- **Episodes:** {{ dataset.episodes }}
- **Frames:** {{ dataset.frames }}
- **Frame rate:** {{ dataset.fps }} FPS
{% endif %}
{% if training %}
## Training run

| Setting | Value |
| --- | --- |
| Training steps | {{ training.steps }} |
| Batch size | {{ training.batch_size }} |
{% if training.optimizer %}| Optimizer | {{ training.optimizer }} |
{% endif %}{% if training.lr %}| Learning rate | {{ training.lr }} |
{% endif %}{% if training.seed is not none %}| Seed | {{ training.seed }} |
{% endif %}| LeRobot version | {{ training.lerobot_version }} |
{% endif %}
## Citation

Rolling Diffusion Policy follows Jung et al.; please cite it together with LeRobot:

```bibtex
@misc{cadene2024lerobot,
    author = {Cadene, Remi and Alibert, Simon and Soare, Alexander and Gallouedec, Quentin and Zouitine, Adil and Palma, Steven and Kooijmans, Pepijn and Aractingi, Michel and Shukor, Mustafa and Aubakirova, Dana and Russi, Martino and Capuano, Francesco and Pascal, Caroline and Choghari, Jade and Moss, Jess and Wolf, Thomas},
    title = {LeRobot: State-of-the-art Machine Learning for Real-World Robotics in Pytorch},
    howpublished = "\\url{https://github.com/huggingface/lerobot}",
    year = {2024}
}
```
"""


def rdp_context(cfg: RollingDiffusionConfig) -> dict[str, Any]:
    """The RDP-specific values the card shows."""
    names = ("horizon", "num_inference_steps", "num_init_steps", "p_init", "prediction_type",
             "noise_schedule", "noise_shift", "n_obs_steps", "n_action_steps", "dim_model", "n_layers", "n_heads",
             "feedforward_activation", "vision_backbone", "use_group_norm", "use_ema", "ema_power",
             "ema_max_decay", "num_noise_draws", "optimizer_lr", "scheduler_name", "scheduler_warmup_steps",
             "scheduler_decay_steps", "training_threads", "global_cond",
             "adaln_zero")
    ctx = {name: getattr(cfg, name) for name in names}
    ctx["image"] = bool(cfg.image_features)
    ctx["env_state"] = cfg.env_state_feature is not None
    ctx["num_parameters"] = count_parameters(cfg)
    return ctx


def saved_evaluation(checkpoint_dir: Path | None) -> dict[str, Any] | None:
    """The checkpoint's own evaluation: ``lerobot-eval``'s ``eval_info.json`` in the folder the policy
    was loaded from (``lerobot-eval --output_dir=<checkpoint>`` writes it there), or None."""
    import json

    info = Path(checkpoint_dir) / "eval_info.json" if checkpoint_dir else None
    if info is None or not info.is_file():
        return None
    overall = json.loads(info.read_text()).get("overall", {})
    if not all(k in overall for k in ("avg_max_reward", "pc_success", "n_episodes")):
        return None
    return {k: overall[k] for k in ("avg_max_reward", "pc_success", "n_episodes")}


def env_context(cfg: TrainPipelineConfig | None) -> dict[str, Any]:
    """The environment of the training run (``--env.*``), if it named one."""
    env = getattr(cfg, "env", None)
    return {"type": getattr(env, "type", None), "obs_type": getattr(env, "obs_type", None)}


def count_parameters(cfg: RollingDiffusionConfig) -> int:
    """The network's size, from its config alone: built once, without loading pretrained backbone
    weights (the count is the same)."""
    import copy

    from .rolling_model import RollingDiffusionModel

    cfg = copy.copy(cfg)
    cfg.pretrained_backbone_weights = None
    return sum(p.numel() for p in RollingDiffusionModel(cfg).parameters())


def build_model_card(
    config: RollingDiffusionConfig,
    dataset_repo_id: str | None,
    model_type: str,
    license: str | None,  # noqa: A002 - LeRobot's argument name
    tags: list[str] | None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta: Any = None,
    checkpoint_dir: Path | None = None,
) -> ModelCard:
    """Render the card; same signature (after ``config``) as ``PreTrainedPolicy.generate_model_card``."""
    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []).union({"robotics", "lerobot", model_type, "rolling_diffusion",
                                            "diffusion-policy"})),
        model_name=model_type,
        datasets=dataset_repo_id,
    )
    context = build_card_context(cfg, dataset_meta, config.input_features, config.output_features)
    context.update(
        policy_repo_id=getattr(config, "repo_id", None),
        dataset_repo_id=dataset_repo_id,
        install_command=INSTALL_COMMAND,
        rdp=rdp_context(config),
        env=env_context(cfg),
        evaluation=saved_evaluation(checkpoint_dir),
    )
    card = ModelCard.from_template(card_data, template_str=TEMPLATE, **context)
    validate_card_offline(card)
    return card


def validate_card_offline(card: ModelCard) -> None:
    """Check locally what the Hub's validate-yaml endpoint would: the header parses back and holds
    LeRobot's metadata. Raises ``ValueError`` naming what is missing."""
    data = ModelCard(str(card)).data.to_dict()
    missing = [key for key in REQUIRED_METADATA if not data.get(key)]
    if missing:
        raise ValueError(f"Model card metadata lacks {missing}; got {sorted(data)}.")
    if "rolling_diffusion" not in data["tags"]:
        raise ValueError(f"Model card tags {data['tags']} lack 'rolling_diffusion'.")
