"""Resuming lerobot-train from a checkpoint continues the same run; multi-process (DDP) training.

Resume: an uninterrupted 4-step run (``--save_freq=2``, so it also leaves the step-2 checkpoint), and a
run resumed from a copy of that step-2 checkpoint with LeRobot 0.6.1's CLI
``lerobot-train --resume=true --config_path=<ckpt>/pretrained_model/train_config.json``. LeRobot
restores the step, optimizer, scheduler and RNG (torch/numpy/python) state and fast-forwards its
``EpisodeAwareSampler`` (a function of seed and epoch), so the resumed run sees the same batches.

It is *not* bit-exact, because of LeRobot, not of this policy: after restoring the RNG, LeRobot creates a
new DataLoader iterator, and creating one draws the workers' base seed from the global torch RNG
(``DataLoader`` has no ``generator``), so every later draw -- this policy's diffusion times and noise,
the random crop -- is shifted by one. Measured with the settings below: weights off by 2.3e-3 (max abs)
after the two resumed steps, which themselves moved the weights by 1.5e-3. Run through
``private_loader_rng`` (each DataLoader gets its own generator) the resumed run is bit-identical to the
uninterrupted one, which the last resume test checks: the policy itself keeps no state that a checkpoint
loses.

Tolerance of the plain resume: both runs start step 3 from identical weights and optimizer state and
differ only in their random draws. One Adam step moves each parameter by ``lr_t * |m_t| / sqrt(v_t)``,
and with bias correction Cauchy-Schwarz gives ``|m_t| / sqrt(v_t) <= c_t = sqrt(sum_k a_k^2 / b_k)``
(``a_k``, ``b_k``: the normalised EMA weights of beta1, beta2), about 1.001 at t = 3, 4. So
``max |w_resumed - w_full| <= 2 * sum_t c_t * lr_t`` over the resumed steps, for any gradients.
"""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import BIN, run_cli
from safetensors.torch import load_file

from lerobot_rdp import RollingDiffusionPolicy
from lerobot_rdp.modeling_rolling_diffusion import TRAINING_WEIGHTS_NAME

BETAS = (0.95, 0.999)  # RollingDiffusionConfig.optimizer_betas default
LR, WARMUP, STEPS = 1e-3, 2, 4
# lr high enough and warm-up short enough that the resumed steps move the weights far more than float
# noise, and the scheduler state matters.
COMMON = [
    "--policy.type=rolling_diffusion", "--dataset.repo_id=local/synthetic_pusht",
    "--batch_size=4", "--num_workers=0", "--policy.device=cpu", "--policy.push_to_hub=false",
    "--wandb.enable=false", "--policy.dim_model=64", "--policy.n_layers=2",
    "--policy.spatial_softmax_num_keypoints=8", f"--policy.optimizer_lr={LR}",
    f"--policy.scheduler_warmup_steps={WARMUP}", "--seed=7", "--log_freq=1",
]


def _weights(ckpt: Path) -> dict[str, torch.Tensor]:
    """The raw training weights (model.safetensors holds their EMA)."""
    saved = load_file(str(ckpt / "pretrained_model" / TRAINING_WEIGHTS_NAME))
    return {k: v for k, v in saved.items() if k.startswith("raw.")}


def _ema(ckpt: Path) -> tuple[dict[str, torch.Tensor], int]:
    saved = load_file(str(ckpt / "pretrained_model" / TRAINING_WEIGHTS_NAME))
    return load_file(str(ckpt / "pretrained_model" / "model.safetensors")), int(saved["ema_step"].item())


def _state(ckpt: Path) -> tuple[dict, dict, dict, list]:
    ts = ckpt / "training_state"
    return (json.loads((ts / "training_step.json").read_text()),
            json.loads((ts / "scheduler_state.json").read_text()),
            load_file(str(ts / "optimizer_state.safetensors")),
            json.loads((ts / "optimizer_param_groups.json").read_text()))


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max((a[k].double() - b[k].double()).abs().max().item() for k in a)


def _train_and_resume(base: Path, data: Path, launcher: list[str]) -> tuple[Path, Path, str]:
    full, resumed = base / "full", base / "resumed"
    run_cli([*launcher, *COMMON, f"--dataset.root={data}", f"--output_dir={full}", f"--steps={STEPS}",
             "--save_freq=2"], cwd=base)
    (resumed / "checkpoints").mkdir(parents=True)
    shutil.copytree(full / "checkpoints" / "000002", resumed / "checkpoints" / "000002")
    config_path = resumed / "checkpoints" / "000002" / "pretrained_model" / "train_config.json"
    proc = run_cli([*launcher, "--resume=true", f"--config_path={config_path}", f"--steps={STEPS}",
                    f"--output_dir={resumed}"], cwd=base)
    return full / "checkpoints", resumed / "checkpoints", proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def runs(synthetic_dataset, tmp_path_factory):
    """The plain lerobot-train CLI."""
    return _train_and_resume(tmp_path_factory.mktemp("resume"), synthetic_dataset, ["lerobot-train"])


@pytest.fixture(scope="module")
def runs_private_rng(synthetic_dataset, tmp_path_factory):
    """lerobot-train with private_loader_rng (this file run as a script)."""
    return _train_and_resume(tmp_path_factory.mktemp("resume_rng"), synthetic_dataset, ["python", __file__])


def _lrs() -> list[float]:
    """The learning rate of each update, from LeRobot's own scheduler config."""
    from conftest import small_config

    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=LR)
    sched = small_config(scheduler_warmup_steps=WARMUP).get_scheduler_preset().build(opt, STEPS)
    lrs = []
    for _ in range(STEPS):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return lrs


def _adam_ratio_bound(t: int) -> float:
    """max |m_hat_t| / sqrt(v_hat_t) over all gradient sequences (Cauchy-Schwarz)."""
    b1, b2 = BETAS
    a = [(1 - b1) * b1 ** (t - k) / (1 - b1**t) for k in range(1, t + 1)]
    b = [(1 - b2) * b2 ** (t - k) / (1 - b2**t) for k in range(1, t + 1)]
    return sum(x * x / y for x, y in zip(a, b, strict=True)) ** 0.5


@pytest.mark.slow
def test_resume_continues_step_optimizer_and_scheduler(runs):
    full, resumed, log = runs
    assert sorted(p.name for p in resumed.iterdir()) == ["000002", "000004", "last"]
    assert "Resuming data order at epoch 0, sample 8" in log
    step_f, sched_f, opt_f, groups_f = _state(full / "000004")
    step_r, sched_r, opt_r, groups_r = _state(resumed / "000004")
    assert step_f["step"] == step_r["step"] == STEPS
    assert sched_f == sched_r and sched_r["last_epoch"] == STEPS
    assert groups_f == groups_r and tuple(groups_r[0]["betas"]) == BETAS
    # Adam's per-parameter step counters carried on from the checkpoint (4; a fresh optimizer: 2).
    counters = {v.item() for k, v in opt_r.items() if k.endswith("/step")}
    assert counters == {float(STEPS)}


@pytest.mark.slow
def test_resume_weights_within_the_adam_bound(runs):
    full, resumed, _ = runs
    w2, w4, w4_resumed = _weights(full / "000002"), _weights(full / "000004"), _weights(resumed / "000004")
    lrs = _lrs()
    assert lrs[2:] == pytest.approx([LR, LR / 2])
    bound = 2 * sum(_adam_ratio_bound(t) * lrs[t - 1] for t in range(3, STEPS + 1))  # ~3.0e-3
    moved, diff = _max_diff(w2, w4), _max_diff(w4, w4_resumed)
    assert moved > 1e-3, f"the resumed steps barely moved the weights ({moved})"
    assert diff <= bound, f"resumed weights off by {diff} > {bound}"
    assert _max_diff(w2, w4_resumed) > 1e-3  # the resumed run did train
    policy = RollingDiffusionPolicy.from_pretrained(resumed / "last" / "pretrained_model")
    assert all(torch.isfinite(p).all() for p in policy.parameters())


@pytest.mark.slow
def test_resume_is_bit_exact_with_a_private_loader_rng(runs_private_rng):
    full, resumed, _ = runs_private_rng
    w4, w4_resumed = _weights(full / "000004"), _weights(resumed / "000004")
    assert all(torch.equal(w4[k], w4_resumed[k]) for k in w4)
    # The EMA went on from the checkpoint's average and step count, not from the raw weights.
    (ema_f, step_f), (ema_r, step_r) = _ema(full / "000004"), _ema(resumed / "000004")
    assert step_f == step_r == STEPS
    assert all(torch.equal(ema_f[k], ema_r[k]) for k in ema_f)
    assert not all(torch.equal(ema_f[k], w4["raw." + k]) for k in ema_f)
    opt_f, opt_r = _state(full / "000004")[2], _state(resumed / "000004")[2]
    assert all(torch.equal(opt_f[k], opt_r[k]) for k in opt_f)


def _two_constant_rate_steps(data: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A finished 2-step run at a constant rate: its folder and the train config a resume goes on from."""
    out = tmp_path / "run"
    run_cli(["lerobot-train", *COMMON, "--policy.scheduler_name=constant", f"--dataset.root={data}",
             f"--output_dir={out}", "--steps=2", "--save_freq=2"], cwd=tmp_path)
    return out, out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"


@pytest.mark.slow
def test_a_finished_constant_rate_run_trains_on_to_more_steps(synthetic_dataset, tmp_path):
    """``--resume=true --steps=N`` past the budget a run finished at, as benchmarks/learning_curve.py
    trains a fixed-step run on: the step, Adam's counters and the constant rate go on from the
    checkpoint, and the new budget is saved with the run."""
    out, config_path = _two_constant_rate_steps(synthetic_dataset, tmp_path)
    run_cli(["lerobot-train", f"--config_path={config_path}", "--resume=true", "--steps=4"], cwd=tmp_path)
    ckpts = out / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["000002", "000004", "last"]
    step, sched, opt, groups = _state(ckpts / "000004")
    assert step["step"] == 4 and sched["last_epoch"] == 4
    assert groups[0]["lr"] == pytest.approx(LR)  # the rate after warm-up, not decayed
    assert {v.item() for k, v in opt.items() if k.endswith("/step")} == {4.0}
    assert json.loads((ckpts / "000004" / "pretrained_model" / "train_config.json").read_text())["steps"] == 4
    assert _max_diff(_weights(ckpts / "000002"), _weights(ckpts / "000004")) > 1e-3


@pytest.mark.slow
def test_a_constant_rate_run_ends_with_a_linear_anneal_when_resumed_with_the_decay_schedule(
        synthetic_dataset, tmp_path):
    """A constant-rate run resumed with ``--scheduler.type=constant_then_linear_decay`` and a new end
    keeps its rate until the anneal starts and reaches zero at the last step, as a cosine run ends,
    and the checkpoint records the schedule it was trained to."""
    out, config_path = _two_constant_rate_steps(synthetic_dataset, tmp_path)
    run_cli(["lerobot-train", f"--config_path={config_path}", "--resume=true", "--steps=6",
             "--scheduler.type=constant_then_linear_decay", "--scheduler.num_decay_steps=2"], cwd=tmp_path)
    ckpts = out / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["000002", "000004", "000006", "last"]
    assert _state(ckpts / "000004")[3][0]["lr"] == pytest.approx(LR)  # the anneal starts at step 4
    step, sched, _, groups = _state(ckpts / "000006")
    assert step["step"] == 6 and sched["last_epoch"] == 6 and groups[0]["lr"] == 0.0
    saved = json.loads((ckpts / "000006" / "pretrained_model" / "train_config.json").read_text())
    assert saved["scheduler"] == {"type": "constant_then_linear_decay", "num_warmup_steps": WARMUP,
                                  "num_decay_steps": 2}


@pytest.mark.slow
def test_a_fresh_run_with_scheduler_decay_steps_anneals_its_last_steps(synthetic_dataset, tmp_path):
    """``--policy.scheduler_decay_steps`` on a new run: the policy's preset is the plugin's schedule,
    the saved train config names it (so a resume parses it back), and the rate ends at zero."""
    out = tmp_path / "run"
    run_cli(["lerobot-train", *COMMON, "--policy.scheduler_name=constant", "--policy.scheduler_decay_steps=2",
             f"--dataset.root={synthetic_dataset}", f"--output_dir={out}", "--steps=4", "--save_freq=2"],
            cwd=tmp_path)
    ckpts = out / "checkpoints"
    assert _state(ckpts / "000002")[3][0]["lr"] == pytest.approx(LR)
    assert _state(ckpts / "000004")[3][0]["lr"] == 0.0
    saved = json.loads((ckpts / "000004" / "pretrained_model" / "train_config.json").read_text())
    assert saved["scheduler"]["type"] == "constant_then_linear_decay"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def launch_two_ranks(cmd_for_port, cwd: Path, out: Path, timeout: int = 240, tries: int = 2) -> str:
    """Run a two-rank launch on a free port; its log. A gloo rendezvous on a loaded 2-core machine can
    hang for good; such a try is killed with all its ranks (``run_cli``) and retried on a new port, and
    a second hang fails the test."""
    for _ in range(tries):
        shutil.rmtree(out, ignore_errors=True)
        try:
            proc = run_cli(cmd_for_port(free_port()), cwd=cwd, timeout=timeout)
        except subprocess.TimeoutExpired as hung:
            log = (hung.output or "") + (hung.stderr or "")
            continue
        return proc.stdout + proc.stderr
    pytest.fail(f"two-rank launch hung {tries} times; last log:\n{log[-4000:]}")


def test_a_hung_two_rank_launch_is_killed_retried_and_reported(tmp_path):
    """The launcher's guard: a launch that never ends is killed (with its children) and retried, and a
    second hang fails with its log instead of hanging the suite."""
    ports = []
    hang = lambda port: ports.append(port) or ["python", "-c", "print('started', flush=True); "  # noqa: E731
                                                "import time; time.sleep(60)"]
    with pytest.raises(pytest.fail.Exception, match="hung 2 times(.|\n)*started"):
        launch_two_ranks(hang, tmp_path, tmp_path / "out", timeout=2)
    assert len(ports) == 2


@pytest.mark.slow
def test_accelerate_two_cpu_processes(synthetic_dataset, tmp_path):
    """Two-process DDP on CPU (gloo) trains and writes a checkpoint that loads.

    ``accelerate launch --cpu --num_processes 2`` starts a *single* process in accelerate 1.16 (its CPU
    path only goes multi-process through ``--mpirun_hostfile``), so this uses ``--multi_gpu``, which
    launches through torchrun; LeRobot then builds ``Accelerator(cpu=True)`` (policy.device=cpu), which
    sees WORLD_SIZE=2 and picks MULTI_CPU with the gloo backend. LeRobot wraps the policy with
    ``find_unused_parameters=True``; PyTorch's reducer warns when that flag found nothing to skip, which
    shows that every parameter of the image policy gets a gradient (no unused encoder head).
    """
    out = tmp_path / "ddp"
    log = launch_two_ranks(lambda port: [
        "accelerate", "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
        "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(port),
        str(BIN / "lerobot-train"), *COMMON, f"--dataset.root={synthetic_dataset}", f"--output_dir={out}",
        "--steps=2", "--save_freq=2"], tmp_path, out)
    # 0.6.1: "4 x 2 = 8"; LeRobot main: "4 x 2 dp workers x 1 grad accum = 8"
    assert re.search(r"Effective batch size: 4 x 2( dp workers x 1 grad accum)? = 8", log)
    assert log.count("did not find any unused parameters in the forward pass") == 2  # one per rank
    state = json.loads((out / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert state["step"] == 2 and state["batch_size"] == 4
    assert state.get("num_processes", state.get("dp_world_size")) == 2  # main renamed it
    policy = RollingDiffusionPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert policy.config.image_features and all(torch.isfinite(p).all() for p in policy.parameters())


@pytest.mark.parametrize("inputs", ["image", "keypoints"])
def test_every_parameter_gets_a_gradient(inputs):
    """DDP without find_unused_parameters fails ("Expected to have finished reduction ...") if a
    parameter gets no gradient. One training loss must reach every parameter."""
    from conftest import image_features, small_config

    cfg = small_config(image_features() if inputs == "image" else None, spatial_softmax_num_keypoints=8,
                       crop_shape=(84, 84))
    policy = RollingDiffusionPolicy(cfg).train()
    b, t, w = 2, cfg.n_obs_steps, cfg.horizon
    batch = {k: torch.rand(b, t, *ft.shape) for k, ft in cfg.input_features.items()}
    batch["action"], batch["action_is_pad"] = torch.rand(b, w, 2) * 2 - 1, torch.zeros(b, w, dtype=torch.bool)
    torch.manual_seed(0)
    loss, _ = policy.forward(batch)
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"parameters without a gradient (DDP would need find_unused_parameters): {missing}"



def private_loader_rng() -> None:
    """Give every DataLoader without a ``generator`` its own one, so that creating its iterator (which
    draws the workers' base seed) no longer advances the global torch RNG."""
    init = torch.utils.data.DataLoader.__init__

    def patched(self, *args, **kwargs):
        if kwargs.get("generator") is None:
            kwargs["generator"] = torch.Generator().manual_seed(0)
        init(self, *args, **kwargs)

    torch.utils.data.DataLoader.__init__ = patched


if __name__ == "__main__":  # python tests/test_resume.py <lerobot-train args>: with private_loader_rng
    sys.argv = ["lerobot-train", *sys.argv[1:]]
    private_loader_rng()
    from lerobot.scripts.lerobot_train import main

    main()
