"""On-disk format of N2M raw rollouts (version 1), design §5 "Raw data".

A rollout directory holds ``manifest.json`` and one ``rollout_<index:05d>.npz`` per finished
trial, success or not (failures are data for analysis; only successes are training labels).
Every file is written atomically (temporary file + ``os.replace``), the rollout file before its
manifest entry, so the manifest never lists a partial file; a killed collection resumes at the
trials the manifest lacks (a file without an entry is simply rewritten).

``manifest.json``::

    {"format_version": 1, "task": "pick", "policy": "expert",
     "collect": {"base_seed": 0, "region": "collection", ...},
     "rollouts": [{"index": 0, "file": "rollout_00000.npz", "seed": 0, "success": true,
                   "reason": null, "X_WB": [x, y, theta], "num_points": 182306,
                   "wall_time_s": 3.1}, ...],
     "stats": {"attempts": 21, "successes": 20, "wall_time_s": 80.2}}

Each ``rollout_<index>.npz`` (plain ``np.savez_compressed``; no pickled objects):

=================  ==============  ==========================================================
key                shape, dtype    meaning
=================  ==============  ==========================================================
``format_version`` () i64          1
``index``          () i64          trial index within the collection
``seed``           () i64          trial seed (scene randomization, reset, start pose, noise)
``X_WB``           (3,) f64        start base pose [x, y, θ] in world — the label p if success
``success``        () bool         the task's success predicate at the end
``xyz``            (N, 3) f32      stitched scene cloud S, world frame, robot pixels removed
``rgb``            (N, 3) u8       its colours
``p_WTarget``      (3,) f64        manipulation target (object) position in world
``intrinsics``     (6,) f64        head camera [width, height, fx, fy, cx, cy] (pixels)
``X_BC``           (4, 4) f64      head depth camera in the planar base frame B (z = 0 floor)
``depth_range_m``  (2,) f64        the sensor's valid z-depth range [z_near, z_far]
``robot_mask``     (H, W) bool     pixels where the robot's own body covers the head camera
``metadata_json``  () str          JSON: task, policy, reason, scene_offsets, X_WB_reference,
                                   sim_time_s, wall_time_s, num_captures, stitch_voxel_m, …
=================  ==============  ==========================================================
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from n2m_drake.cli import UserError
from n2m_drake.n2m.data.render import CameraModel
from n2m_drake.perception.camera import CameraIntrinsics
from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.runs import read_manifest_json, write_atomic, write_json

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
ROLLOUT_KEYS = (
    "format_version",
    "index",
    "seed",
    "X_WB",
    "success",
    "xyz",
    "rgb",
    "p_WTarget",
    "intrinsics",
    "X_BC",
    "depth_range_m",
    "robot_mask",
    "metadata_json",
)


class RolloutFormatError(UserError, ValueError):
    """A rollout file or manifest is missing, truncated, corrupt or of another version."""


@dataclass
class SceneCapture:
    """What the robot records at the start pose, before the policy runs."""

    cloud: PointCloudXYZRGB
    camera: CameraModel
    p_WTarget: np.ndarray
    X_WB: np.ndarray
    metadata: dict = field(default_factory=dict)


@dataclass
class Rollout:
    """One raw N2M datum: (S, X_WB, success) plus what augmentation needs to re-render S."""

    index: int
    seed: int
    X_WB: np.ndarray
    success: bool
    cloud: PointCloudXYZRGB
    camera: CameraModel
    p_WTarget: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.X_WB = np.asarray(self.X_WB, dtype=np.float64).reshape(3)
        self.p_WTarget = np.asarray(self.p_WTarget, dtype=np.float64).reshape(3)


def rollout_filename(index: int) -> str:
    return f"rollout_{index:05d}.npz"


def save_rollout(path: str | Path, rollout: Rollout) -> None:
    """Writes one rollout atomically (compressed npz, the keys of the module docstring)."""
    K = rollout.camera.intrinsics
    mask = rollout.camera.robot_mask
    if mask is None:
        mask = np.zeros((K.height, K.width), dtype=bool)
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        format_version=np.int64(FORMAT_VERSION),
        index=np.int64(rollout.index),
        seed=np.int64(rollout.seed),
        X_WB=rollout.X_WB.astype(np.float64),
        success=np.bool_(rollout.success),
        xyz=rollout.cloud.xyz.astype(np.float32),
        rgb=rollout.cloud.rgb.astype(np.uint8),
        p_WTarget=rollout.p_WTarget.astype(np.float64),
        intrinsics=np.array([K.width, K.height, K.fx, K.fy, K.cx, K.cy], dtype=np.float64),
        X_BC=np.asarray(rollout.camera.X_BC, dtype=np.float64),
        depth_range_m=np.array([rollout.camera.z_near_m, rollout.camera.z_far_m]),
        robot_mask=np.asarray(mask, dtype=bool),
        metadata_json=np.array(json.dumps(rollout.metadata, sort_keys=True)),
    )
    write_atomic(path, buffer.getvalue())


def load_rollout(path: str | Path) -> Rollout:
    """Reads one rollout; raises RolloutFormatError naming the file and the reason."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ROLLOUT_KEYS if k not in data.files]
            if missing:
                raise RolloutFormatError(f"{path}: missing arrays {missing}")
            version = int(data["format_version"])
            if version != FORMAT_VERSION:
                raise RolloutFormatError(
                    f"{path}: format_version {version}, this code reads {FORMAT_VERSION}"
                )
            w, h, fx, fy, cx, cy = (float(v) for v in data["intrinsics"])
            z_near, z_far = (float(v) for v in data["depth_range_m"])
            camera = CameraModel(
                CameraIntrinsics(int(w), int(h), fx, fy, cx, cy),
                data["X_BC"],
                z_near,
                z_far,
                data["robot_mask"],
            )
            return Rollout(
                index=int(data["index"]),
                seed=int(data["seed"]),
                X_WB=data["X_WB"],
                success=bool(data["success"]),
                cloud=PointCloudXYZRGB(data["xyz"], data["rgb"]),
                camera=camera,
                p_WTarget=data["p_WTarget"],
                metadata=json.loads(str(data["metadata_json"])),
            )
    except RolloutFormatError:
        raise
    except FileNotFoundError as e:
        raise RolloutFormatError(f"{path}: rollout file not found") from e
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise RolloutFormatError(f"{path}: corrupt or truncated rollout file ({e})") from e


def manifest_entry(rollout: Rollout, file: str, info: dict | None = None) -> dict:
    """The manifest's summary of one rollout."""
    entry = {
        "index": rollout.index,
        "file": file,
        "seed": rollout.seed,
        "success": rollout.success,
        "reason": rollout.metadata.get("reason"),
        "X_WB": [float(v) for v in rollout.X_WB],
        "num_points": len(rollout.cloud),
    }
    entry.update(info or {})
    return entry


class RolloutWriter:
    """Keeps a rollout directory's manifest; resumes from an existing one."""

    def __init__(self, root: str | Path, task: str, policy: str, collect: dict | None = None):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.root / MANIFEST
        if path.is_file():
            self.manifest = read_manifest(self.root)
            for key, value in (("task", task), ("policy", policy)):
                if self.manifest[key] != value:
                    raise RolloutFormatError(
                        f"{path}: holds {key} {self.manifest[key]!r}, not {value!r}; "
                        "use another --output_dir"
                    )
        else:
            self.manifest = {
                "format_version": FORMAT_VERSION,
                "task": task,
                "policy": policy,
                "collect": collect or {},
                "rollouts": [],
                "stats": {},
            }

    @property
    def done_indices(self) -> set[int]:
        return {e["index"] for e in self.manifest["rollouts"]}

    @property
    def num_successes(self) -> int:
        return sum(bool(e["success"]) for e in self.manifest["rollouts"])

    def record(self, entry: dict) -> None:
        """Adds (or replaces) the entry of a rollout whose file is already written."""
        rollouts = [e for e in self.manifest["rollouts"] if e["index"] != entry["index"]]
        self.manifest["rollouts"] = sorted([*rollouts, entry], key=lambda e: e["index"])
        self.write()

    def write(self) -> None:
        write_json(self.root / MANIFEST, self.manifest)


def read_manifest(root: str | Path) -> dict:
    """Reads and checks ``manifest.json``; raises RolloutFormatError with the reason."""
    return read_manifest_json(Path(root) / MANIFEST, FORMAT_VERSION, RolloutFormatError, "rollout")


def fingerprint(manifest: dict) -> dict:
    """What a collection holds, from its manifest, as short SHA-256 digests: ``outcomes``
    (every rollout's index, seed, scene, start pose and success: which rollouts these are) and
    ``captures`` (each stored scene cloud's size: how they were captured, which another capture
    rule or renderer changes while the outcomes stay)."""
    rollouts = manifest.get("rollouts", [])

    def digest(rows) -> str:
        return hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]

    outcomes = [
        [e["index"], e["seed"], e.get("scene"), [round(float(v), 6) for v in e["X_WB"]],
         bool(e["success"])]
        for e in rollouts
    ]  # fmt: skip
    return {
        "rollouts": len(rollouts),
        "outcomes": digest(outcomes),
        "captures": digest([[e["index"], e.get("num_points")] for e in rollouts]),
    }


def load_rollouts(
    root: str | Path, *, successful_only: bool = True, lenient: bool = False
) -> tuple[list[Rollout], list[str]]:
    """Loads the rollouts the manifest lists (by default only the successful ones).

    A bad file raises RolloutFormatError, or with ``lenient`` is reported in the returned
    list of errors while the rest still load. Returns (rollouts, errors).
    """
    root = Path(root)
    rollouts, errors = [], []
    for entry in read_manifest(root)["rollouts"]:
        if successful_only and not entry["success"]:
            continue
        try:
            rollouts.append(load_rollout(root / entry["file"]))
        except RolloutFormatError as e:
            if not lenient:
                raise
            errors.append(str(e))
    return rollouts, errors
