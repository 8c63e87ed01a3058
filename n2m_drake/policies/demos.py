"""On-disk demonstration format (version 1).

A demo directory holds ``manifest.json`` and one ``episode_<index:05d>.npz`` per
episode. The manifest is rewritten atomically after every episode, so a killed
collection resumes at the first missing index and never lists a partial file.

``manifest.json``::

    {"format_version": 1, "task": "pick", "observation": {...}, "action": {...},
     "episodes": [{"index": 0, "file": "episode_00000.npz", "seed": 17,
                   "success": true, "num_steps": 63, "X_WB": [x, y, theta]}, ...]}

Each episode ``.npz`` holds, for T control steps at 10 Hz:

=============  ================  ==================================================
key            shape, dtype      meaning
=============  ================  ==================================================
``images``     (T, H, W, 3) u8   policy-camera RGB seen before each action
``proprio``    (T, P) f32        TCP pose in the base frame + gripper (PROPRIO_NAMES)
``actions``    (T, A) f32        clean expert action (ACTION_NAMES) — the BC label
``X_WB``       (3,) f64          base pose [x, y, θ] the episode ran from
``seed``       () i64            trial seed (scene randomization + noise)
``success``    () bool           the task's success predicate at the end
=============  ================  ==================================================
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from n2m_drake.cli import UserError
from n2m_drake.runs import read_manifest_json, write_atomic, write_json

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# Proprioception, all in the robot base frame B.
PROPRIO_NAMES = ("tcp_x_m", "tcp_y_m", "tcp_z_m", "tcp_cos_yaw", "tcp_sin_yaw", "gripper_width_m")
# Actions per 0.1 s step in the base frame; gripper: 1 = close, 0 = open.
ACTION_NAMES = ("dx_m", "dy_m", "dz_m", "dyaw_rad", "gripper_close")
EPISODE_KEYS = ("images", "proprio", "actions", "X_WB", "seed", "success")


class DemoFormatError(UserError, ValueError):
    """A demo file or manifest is missing, truncated, corrupt or of another version."""


@dataclass
class Episode:
    images: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    X_WB: np.ndarray
    seed: int
    success: bool

    def __post_init__(self) -> None:
        T = len(self.actions)
        if self.images.ndim != 4 or self.images.shape[0] != T or self.images.shape[-1] != 3:
            raise DemoFormatError(
                f"images must be (T, H, W, 3) with T={T}, got {self.images.shape}"
            )
        if self.proprio.shape != (T, len(PROPRIO_NAMES)):
            raise DemoFormatError(
                f"proprio must be ({T}, {len(PROPRIO_NAMES)}), got {self.proprio.shape}"
            )
        if self.actions.shape != (T, len(ACTION_NAMES)):
            raise DemoFormatError(
                f"actions must be ({T}, {len(ACTION_NAMES)}), got {self.actions.shape}"
            )

    @property
    def num_steps(self) -> int:
        return len(self.actions)


def episode_filename(index: int) -> str:
    return f"episode_{index:05d}.npz"


def save_episode(path: str | Path, episode: Episode) -> None:
    """Writes one episode atomically (compressed npz)."""
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        images=episode.images.astype(np.uint8),
        proprio=episode.proprio.astype(np.float32),
        actions=episode.actions.astype(np.float32),
        X_WB=np.asarray(episode.X_WB, dtype=np.float64),
        seed=np.int64(episode.seed),
        success=np.bool_(episode.success),
    )
    write_atomic(path, buffer.getvalue())


def load_episode(path: str | Path) -> Episode:
    """Reads one episode; raises DemoFormatError naming the file if it is unusable."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in EPISODE_KEYS if k not in data.files]
            if missing:
                raise DemoFormatError(f"{path}: missing arrays {missing}")
            return Episode(
                images=data["images"],
                proprio=data["proprio"],
                actions=data["actions"],
                X_WB=data["X_WB"],
                seed=int(data["seed"]),
                success=bool(data["success"]),
            )
    except DemoFormatError:
        raise
    except FileNotFoundError as e:
        raise DemoFormatError(f"{path}: episode file not found") from e
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise DemoFormatError(f"{path}: corrupt or truncated episode file ({e})") from e


class DemoWriter:
    """Appends episodes to a demo directory; resumes from an existing manifest."""

    def __init__(self, root: str | Path, task: str, metadata: dict | None = None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        manifest_path = self.root / MANIFEST
        if manifest_path.is_file():
            self.manifest = read_manifest(self.root)
            if self.manifest["task"] != task:
                raise DemoFormatError(
                    f"{manifest_path}: holds task {self.manifest['task']!r}, not {task!r}"
                )
        else:
            self.manifest = {
                "format_version": FORMAT_VERSION,
                "task": task,
                "proprio_names": list(PROPRIO_NAMES),
                "action_names": list(ACTION_NAMES),
                "metadata": metadata or {},
                "episodes": [],
            }

    @property
    def done_indices(self) -> set[int]:
        return {e["index"] for e in self.manifest["episodes"]}

    def add(self, index: int, episode: Episode | None, info: dict | None = None) -> None:
        """Saves episode ``index`` and records it in the manifest (both atomic).

        ``episode=None`` records a trial that produced no steps (e.g. its start
        pose was in collision): listed with ``file: null`` so it is not retried.
        """
        if episode is None:
            entry = {"index": index, "file": None, "success": False, "num_steps": 0}
        else:
            name = episode_filename(index)
            save_episode(self.root / name, episode)
            entry = {
                "index": index,
                "file": name,
                "seed": episode.seed,
                "success": episode.success,
                "num_steps": episode.num_steps,
                "X_WB": [float(v) for v in episode.X_WB],
            }
        entry.update(info or {})
        self.manifest["episodes"] = sorted(
            [e for e in self.manifest["episodes"] if e["index"] != index] + [entry],
            key=lambda e: e["index"],
        )
        write_json(self.root / MANIFEST, self.manifest)


def read_manifest(root: str | Path) -> dict:
    """Reads and checks ``manifest.json``; raises DemoFormatError with the reason."""
    return read_manifest_json(Path(root) / MANIFEST, FORMAT_VERSION, DemoFormatError, "demo")


def load_demos(root: str | Path, *, successful_only: bool = True, skip_corrupt: bool = False):
    """Loads the episodes listed in the manifest.

    With ``skip_corrupt`` a bad episode file is reported in the returned list of
    errors and the rest still load; otherwise the first bad file raises.
    Returns (episodes, errors).
    """
    root = Path(root)
    manifest = read_manifest(root)
    episodes, errors = [], []
    for entry in manifest["episodes"]:
        if entry["file"] is None or (successful_only and not entry["success"]):
            continue
        try:
            episodes.append(load_episode(root / entry["file"]))
        except DemoFormatError as e:
            if not skip_corrupt:
                raise
            errors.append(str(e))
    return episodes, errors
