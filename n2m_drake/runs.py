"""Run directories and atomic writes: a result never lives apart from its config."""

from __future__ import annotations

import datetime
import io
import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

_UMASK = os.umask(0)
os.umask(_UMASK)


def make_run_dir(output_root: str | Path, task: str, label: str, seed: int) -> Path:
    """Creates ``output_root/<date>/<time>_<task>_<label>_s<seed>/`` (unique) and returns it."""
    now = datetime.datetime.now()
    parent = Path(output_root) / now.strftime("%Y-%m-%d")
    stem = f"{now.strftime('%H-%M-%S')}_{task}_{label}_s{seed}"
    for i in range(1000):
        run_dir = parent / (stem if i == 0 else f"{stem}_{i}")
        try:
            run_dir.mkdir(parents=True, exist_ok=False)
            return run_dir
        except FileExistsError:
            continue
    raise RuntimeError(f"could not create a unique run directory under {parent}")


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Writes ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the usual file mode.
        with os.fdopen(fd, mode) as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_figure(path: str | Path, figure, dpi: int = 120, fmt: str | None = None) -> None:
    """Saves a matplotlib figure atomically (`write_atomic`), in `fmt` (default: the path's
    suffix, e.g. ``png`` or ``svg``)."""
    data = io.BytesIO()
    figure.savefig(data, format=fmt or Path(path).suffix.lstrip(".") or "png", dpi=dpi)
    write_atomic(path, data.getvalue())


def write_png(path: str | Path, figure, dpi: int = 120) -> None:
    """Saves a matplotlib figure as PNG, atomically (`write_atomic`)."""
    write_figure(path, figure, dpi, fmt="png")


def write_json(path: str | Path, obj) -> None:
    """Atomically writes ``obj`` as indented JSON."""
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_manifest_json(path: Path, format_version: int, error: type[Exception], kind: str) -> dict:
    """The JSON object at ``path`` whose ``format_version`` is ``format_version``, else
    ``error`` with the reason (missing: "no manifest (is this a <kind> directory?)",
    unparsable, not an object, or another version)."""
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise error(f"{path}: no manifest (is this a {kind} directory?)") from e
    except json.JSONDecodeError as e:
        raise error(f"{path}: corrupt manifest ({e})") from e
    version = manifest.get("format_version") if isinstance(manifest, dict) else None
    if version != format_version:
        raise error(f"{path}: format_version {version!r}, this code reads {format_version}")
    return manifest


def flatten_dict(d, prefix: str = "") -> dict:
    """Nested mappings → one level with dotted keys ({"a": {"b": 1}} → {"a.b": 1})."""
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(flatten_dict(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
