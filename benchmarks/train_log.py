"""Reading `lerobot-train`'s log, and measuring a policy's training pace on this machine from it.

Used by the learning curve and the demo, which both size a run's steps to a wall-clock budget, so that
the learning-rate schedule ends with the budget.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
from datetime import datetime
from pathlib import Path

BIN = Path(sys.executable).parent
# A log record: its time and text. tqdm's bar shares lines with the records, so they are found anywhere.
LOG_RECORD = re.compile(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) (.*?)(?=INFO \d{4}-|$)")
STEP_RECORD = re.compile(r"\bstep:(\d+) ")


def log_records(log: Path) -> list[tuple[datetime, str]]:
    """Every (time, text) record of a lerobot-train log, in order."""
    return [(datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S"), m.group(2))
            for line in log.read_text(errors="replace").replace("\r", "\n").splitlines()
            for m in LOG_RECORD.finditer(line)]


def measure_seconds_per_step(train_args: list[str], work_dir: Path, log: Path, env: dict[str, str],
                             steps: int = 400, first: int = 100) -> float:
    """Seconds per step of ``lerobot-train <train_args>`` here, timed from step ``first`` to ``steps``.

    Past ``first`` the loader's start-up is over; 300 timed steps rather than 100 keep one slow stretch
    of a shared machine from moving the plan of a long run much. ``work_dir`` is removed afterwards.
    """
    shutil.rmtree(work_dir, ignore_errors=True)
    log.parent.mkdir(parents=True, exist_ok=True)
    args = [str(BIN / "lerobot-train"), *train_args, f"--steps={steps}", f"--save_freq={steps}",
            f"--log_freq={math.gcd(first, steps)}",
            f"--output_dir={work_dir}"]
    print("+", " ".join(args), f"> {log}", flush=True)
    with log.open("w") as f:
        subprocess.run(args, check=True, env=env, stdout=f, stderr=subprocess.STDOUT)
    stamps = {int(m.group(1)): when for when, text in log_records(log) if (m := STEP_RECORD.search(text))}
    if first not in stamps or steps not in stamps:
        raise RuntimeError(f"{log} has no log record of step {first} or {steps}: did the calibration run fail?")
    shutil.rmtree(work_dir, ignore_errors=True)
    # The log's clock has whole seconds: a run shorter than one counts as one.
    return max(1.0, (stamps[steps] - stamps[first]).total_seconds()) / (steps - first)
