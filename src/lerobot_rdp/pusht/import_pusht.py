"""``lerobot-rdp-import-pusht``: Diffusion Policy's Push-T zarr -> a local LeRobotDataset v3.

Why an importer: the Hub's ``lerobot/pusht`` holds images (as AV1 video) but no block
keypoints, and needs the Hub; this writes either variant from the original zarr with LeRobot's own
writer, so ``lerobot-train --dataset.repo_id=... --dataset.root=OUT`` can use it offline.

Usage::

    lerobot-rdp-import-pusht --zarr=PATH --root=OUT --variant=keypoints [--episodes=3] [--overwrite=true]
        [--mirror=true]

Reward convention (matches the Hub's ``lerobot/pusht`` bit for bit): ``next.reward[i]`` and
``next.success[i]`` are those of the state *after* action i, i.e. of frame i+1 of the episode;
the last frame, which has no successor, repeats its own. ``next.done`` is True on the last frame.
"""

from __future__ import annotations

import contextlib
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_rdp.pusht.features import FPS, TASK, VARIANTS, build_features
from lerobot_rdp.pusht.geometry import PushTGeometry, mirror_state, mirror_xy
from lerobot_rdp.pusht.source import PushTZarr, load_pusht_zarr


@dataclass
class ImportPushTConfig:
    """Command-line options (draccus: ``--zarr=PATH`` or ``--zarr PATH``)."""

    # Path of Diffusion Policy's pusht_cchi_v7_replay.zarr.
    zarr: Path | None = None
    # Output dataset directory; it must not exist unless --overwrite=true.
    root: Path | None = None
    # "keypoints" (observation.environment_state, 16 values) or "image" (observation.image, 96x96x3).
    variant: str = "keypoints"
    # Repo id stored in the dataset metadata; defaults to local/pusht_<variant>.
    repo_id: str | None = None
    # Which episodes: a count N (the first N), or a list "[0,5,7]" / "0,5,7". Default: all.
    episodes: str | None = None
    # Replace an existing dataset at --root (only after the new one is complete).
    overwrite: bool = False
    # image variant only: store observation.image as video (AV1) instead of PNG frames.
    video: bool = False
    # keypoints variant only: after the chosen episodes, write each again reflected across the goal
    # T's axis (the line x + y = 512), which doubles the demonstrations; see geometry.mirror_state.
    mirror: bool = False


def parse_episodes(spec: str | None, num_episodes: int) -> list[int]:
    """``None`` -> all; ``"N"`` -> the first N; ``"[a,b]"`` or ``"a,b"`` -> those indices."""
    if spec is None or str(spec).strip() in ("", "None", "all"):
        return list(range(num_episodes))
    text = str(spec).strip()
    is_list = text.startswith("[") or "," in text
    try:
        values = [int(v) for v in text.strip("[]").split(",") if v.strip()]
    except ValueError:
        raise ValueError(
            f"--episodes={spec!r}: expected a count (e.g. 3) or a list (e.g. [0,5,7])."
        ) from None
    if not is_list:
        count = values[0]
        if not 1 <= count <= num_episodes:
            raise ValueError(
                f"--episodes={count}: the zarr has {num_episodes} episodes; use 1..{num_episodes}."
            )
        return list(range(count))
    bad = [v for v in values if not 0 <= v < num_episodes]
    if bad or not values or len(set(values)) != len(values):
        raise ValueError(
            f"--episodes={spec!r}: indices must be distinct and in 0..{num_episodes - 1} (bad: {bad})."
        )
    return values


def episode_frames(src: PushTZarr, ep: int, variant: str, geom: PushTGeometry,
                   mirrored: bool = False) -> list[dict]:
    """All frames of one episode as ``add_frame`` dicts (reward convention: see module docstring);
    ``mirrored``: the episode reflected across the goal T's axis (keypoints only)."""
    start, end = src.episode_range(ep)
    state = src.state[start:end]
    actions = src.action[start:end]
    if mirrored:
        if variant != "keypoints":
            raise ValueError("--mirror=true only applies to --variant=keypoints.")
        state, actions = mirror_state(state), mirror_xy(actions)
    n = end - start
    coverage = np.array([geom.coverage(s[2:5]) for s in state])
    nxt = np.minimum(np.arange(n) + 1, n - 1)  # the state after action i; the last frame repeats
    images = None
    if variant == "image":
        raw = np.asarray(src.img[start:end])
        if raw.min() < 0 or raw.max() > 255:
            raise ValueError(f"Malformed Push-T zarr at {src.path}: data/img values outside 0..255.")
        images = raw.astype(np.uint8)  # the values are whole numbers stored as float32

    frames = []
    for i in range(n):
        reward, success = geom.reward_and_success(coverage[nxt[i]])
        frame = {
            "observation.state": state[i, :2].copy(),
            "action": actions[i].copy(),
            "next.reward": np.array([reward], dtype=np.float32),
            "next.done": np.array([i == n - 1], dtype=bool),
            "next.success": np.array([success], dtype=bool),
            "task": TASK,
        }
        if images is not None:
            frame["observation.image"] = images[i]
        else:
            frame["observation.environment_state"] = geom.keypoints(state[i, 2:5]).astype(np.float32)
        frames.append(frame)
    return frames


def _looks_like_dataset(path: Path) -> bool:
    return path.exists() and (not path.is_dir() or any(path.iterdir()))


def import_pusht(cfg: ImportPushTConfig) -> Path:
    """Write the dataset into a temporary sibling of ``cfg.root``; move it into place when complete.

    Why the detour: an interrupted import must never leave a directory at ``root`` that looks like
    a finished dataset, and ``--overwrite`` must keep the old dataset until the new one is done.
    """
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # heavy import, only when used

    datasets.disable_progress_bars()  # one bar per episode save is noise next to ours

    if cfg.variant not in VARIANTS:
        raise ValueError(f"Unknown variant {cfg.variant!r}; use --variant=image or --variant=keypoints.")
    if cfg.zarr is None or cfg.root is None:
        raise ValueError("Both --zarr=PATH (the Push-T zarr) and --root=OUT (output directory) are required.")
    if cfg.video and cfg.variant != "image":
        raise ValueError("--video=true only applies to --variant=image (keypoints have no images).")
    if cfg.mirror and cfg.variant != "keypoints":
        raise ValueError("--mirror=true only applies to --variant=keypoints (images are not reflected).")
    root = Path(cfg.root).expanduser().resolve()
    if _looks_like_dataset(root) and not cfg.overwrite:
        raise FileExistsError(
            f"{root} already exists and is not empty; refusing to touch it. Choose another --root, "
            "or pass --overwrite=true to replace it once the new dataset is complete."
        )
    src = load_pusht_zarr(cfg.zarr, need_images=cfg.variant == "image")
    episodes = parse_episodes(cfg.episodes, src.num_episodes)
    repo_id = cfg.repo_id or f"local/pusht_{cfg.variant}"
    features = build_features(cfg.variant, cfg.video)
    geom = PushTGeometry()

    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.importing-", dir=root.parent))
    ds = None
    try:
        tmp_root = staging / "dataset"  # LeRobotDataset.create wants a directory that does not exist
        ds = LeRobotDataset.create(
            repo_id=repo_id,
            fps=FPS,
            features=features,
            root=tmp_root,
            robot_type="unknown",
            use_videos=cfg.video,
            # Without videos nothing is decoded: name a decoder instead of letting LeRobot probe
            # torchcodec, whose failed load prints a long traceback where FFmpeg's libraries are missing.
            video_backend=None if cfg.video else "pyav",
            image_writer_threads=4 if cfg.variant == "image" else 0,
        )
        todo = [(ep, False) for ep in episodes] + [(ep, True) for ep in episodes if cfg.mirror]
        for ep, mirrored in tqdm(todo, desc=f"pusht {cfg.variant}", unit="episode"):
            for frame in episode_frames(src, ep, cfg.variant, geom, mirrored):
                ds.add_frame(frame)
            ds.save_episode()
        ds.finalize()
        _remove_empty_dirs(tmp_root / "images")  # the writer's scratch space for PNG frames
        _move_into_place(tmp_root, root, staging)
    except BaseException:
        if ds is not None:
            _abandon(ds)
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return root


def _abandon(ds) -> None:
    """Close a failed dataset's writers and threads before its staging directory is deleted.

    Why: LeRobot's writer finalizes itself on garbage collection, which would write metadata into
    a directory that no longer exists (or print errors about it). Finalizing now writes into the
    staging directory, which the caller deletes next; a failure there changes nothing on disk.
    """
    writer = getattr(ds, "writer", None)
    with contextlib.suppress(Exception):
        if writer is not None:
            writer.finalize()  # also stops its image writer threads; LeRobotDataset.finalize calls it
    with contextlib.suppress(Exception):
        ds.meta.finalize()


def _remove_empty_dirs(path: Path) -> None:
    """Delete ``path`` if it holds nothing but empty directories (never removes a file)."""
    if not path.is_dir():
        return
    for sub in sorted(path.rglob("*"), key=lambda p: len(p.parts), reverse=True):
        if sub.is_dir() and not any(sub.iterdir()):
            sub.rmdir()
    if not any(path.iterdir()):
        path.rmdir()


def _move_into_place(new: Path, root: Path, staging: Path) -> None:
    """Rename ``new`` to ``root``; an old ``root`` is parked in ``staging`` and deleted only after."""
    if root.exists() or root.is_symlink():
        old = staging / "previous"
        root.rename(old)
        try:
            new.rename(root)
        except BaseException:
            old.rename(root)  # put the user's data back
            raise
    else:
        new.rename(root)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns a non-zero exit code with a one-line reason on bad input."""
    import draccus

    cfg = draccus.parse(config_class=ImportPushTConfig, args=list(argv) if argv is not None else None)
    t0 = time.perf_counter()
    try:
        out = import_pusht(cfg)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"lerobot-rdp-import-pusht: error: {e}", file=sys.stderr)
        return 2
    repo_id = cfg.repo_id or f"local/pusht_{cfg.variant}"
    print(
        f"Wrote {out} in {time.perf_counter() - t0:.0f}s; load it with "
        f"LeRobotDataset({repo_id!r}, root={str(out)!r}) or train with "
        f"lerobot-train --dataset.repo_id={repo_id} --dataset.root={out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
