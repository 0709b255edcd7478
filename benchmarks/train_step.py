"""What one training update costs RDP against LeRobot's DiffusionPolicy, the model's work alone.

    python benchmarks/train_step.py [--rounds 8] [--steps 10] [--out FILE.json]

At equal training minutes a policy gets as many updates as its step allows, so this is the exchange
rate between the learning curves' steps and their minutes. Each update is what ``lerobot-train`` runs
per batch: the policy's ``forward`` (its loss), ``backward``, gradient clipping at the config's norm,
the step of the config's optimizer, and ``update()`` where the policy has one (RDP's weight average).
Random normalised keypoints batches of ``--batch-size`` (window 16, two observation frames), one
torch thread, the policies interleaved in ``--rounds`` rounds of ``--steps`` updates each after 5
untimed ones; wall time per update, so run nothing beside it. Policies: RDP with
configs/pusht_keypoints.json's denoiser, the same without ``adaln_zero``, and DP at the benchmarks'
CPU size and at Chi et al.'s (``baselines.py``). The data loading, which ``lerobot-train``'s workers
run beside the update, is the same for every policy and is left out.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from harness import interleaved, machine_info, n_params
from policy_builders import HORIZON, N_OBS_STEPS, SETTINGS, make_dp, make_rdp, shipped_fields
from torch import Tensor, nn

RESULTS = Path(__file__).resolve().parent / "results"


def random_batch(batch_size: int) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(0)
    batch = {k: torch.rand(batch_size, N_OBS_STEPS, *ft.shape, generator=g) * 2 - 1
             for k, ft in SETTINGS["keypoints"].items()}
    batch["action"] = torch.rand(batch_size, HORIZON, 2, generator=g) * 2 - 1
    batch["action_is_pad"] = torch.zeros(batch_size, HORIZON, dtype=torch.bool)
    return batch


def policies() -> dict[str, nn.Module]:
    arch = {k: v for k, v in shipped_fields("keypoints").items() if k != "inference_threads"}
    out = {"RDP (shipped)": make_rdp(SETTINGS["keypoints"], arch)[0]}
    if arch.get("adaln_zero"):
        out["RDP, adaln_zero off"] = make_rdp(SETTINGS["keypoints"], {**arch, "adaln_zero": False})[0]
    out["DP (64, 128, 256)"] = make_dp(SETTINGS["keypoints"], "DDIM", 10, (64, 128, 256))[0]
    out["DP (256, 512, 1024)"] = make_dp(SETTINGS["keypoints"], "DDIM", 10, (256, 512, 1024))[0]
    return out


def updater(policy: nn.Module, batch: dict[str, Tensor]) -> Callable[[], None]:
    """One ``lerobot-train`` update of ``policy`` on ``batch``, with its config's optimizer and clipping."""
    cfg = policy.config
    if hasattr(cfg, "training_threads"):
        cfg.training_threads = 1  # RDP's forward sets the process's threads from it
    preset = cfg.get_optimizer_preset()
    optimizer = preset.build(policy.parameters())
    policy.train()

    def update() -> None:
        loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad()
        if hasattr(policy, "update"):
            policy.update()

    return update


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--steps", type=int, default=10, help="updates per policy per round")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--out", type=Path, default=RESULTS / "train_step_keypoints.json")
    args = p.parse_args()
    for name in ("rounds", "steps", "batch_size"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    torch.manual_seed(0)
    torch.set_num_threads(1)
    batch = random_batch(args.batch_size)
    models = policies()
    updates = {name: updater(policy, batch) for name, policy in models.items()}
    times = interleaved(updates, args.rounds * args.steps, args.rounds, grad=True)

    base = "DP (64, 128, 256)"
    ref = float(np.median(times[base]))
    info = machine_info(1)
    print(f"{info['date']} | {info['cpu']} | batch {args.batch_size}, 1 thread, "
          f"{args.rounds} rounds x {args.steps} updates, interleaved")
    print(f"{'policy':<22} {'params':>8} {'p50 ms':>8} {'p90 ms':>8} {'p50 vs ' + base:>26}")
    rows = []
    for name, t in times.items():
        row = {"policy": name, "params": n_params(models[name]), "p50_ms": float(np.median(t)),
               "p90_ms": float(np.percentile(t, 90)), "vs_dp": float(np.median(t)) / ref}
        rows.append(row)
        print(f"{name:<22} {row['params'] / 1e6:>7.2f}M {row['p50_ms']:>8.1f} {row['p90_ms']:>8.1f} "
              f"{row['vs_dp']:>25.2f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": info, "batch_size": args.batch_size, "rounds": args.rounds,
                                    "steps": args.steps, "rows": rows}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
