"""Run directories: every stage writes its outputs and a manifest, so reruns skip finished work.

A run directory holds one folder per stage (``<run>/<stage>/``) with the stage's outputs and a
``manifest.json``: the stage's parameters, the digests of its inputs (upstream stages' digests and
any input files), the package version, the outputs written and the wall time. A stage's *digest*
is the SHA-256 of its parameters and input digests; a rerun whose digest matches the manifest on
disk skips the stage, a changed parameter changes the digest of that stage and of everything
downstream, so exactly the dependent stages rerun. A stage is marked finished only after its
outputs are written (the manifest is written last, atomically), so an interrupted stage reruns.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Callable

from lego import __version__
from lego.errors import RunDirError

__all__ = ["RunDir", "StageRecord", "digest_files", "digest_params"]

_FORMAT = "lego-run/1"


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def digest_params(params: Any) -> str:
    """SHA-256 of a parameters object (dataclass, dict, list, scalars) in canonical JSON."""
    return hashlib.sha256(json.dumps(_jsonable(params), sort_keys=True).encode()).hexdigest()


def digest_files(paths: list[Path]) -> str:
    """SHA-256 over the names and contents of files (folders are walked, in sorted order)."""
    h = hashlib.sha256()
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        files += sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
    for f in files:
        h.update(str(f.name).encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


@dataclass
class StageRecord:
    stage: str
    digest: str
    params: Any
    inputs: dict[str, str]
    outputs: list[str] = field(default_factory=list)
    seconds: float = 0.0
    skipped: bool = False


class RunDir:
    """A folder of stage outputs with manifests (see module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise RunDirError(f"run directory {self.root} exists and is not a folder")
        marker = self.root / "run.json"
        if marker.exists():
            try:
                fmt = json.loads(marker.read_text()).get("format")
            except (OSError, json.JSONDecodeError) as exc:
                raise RunDirError(f"{marker} is unreadable ({exc}); remove the run directory to start afresh") from None
            if fmt != _FORMAT:
                raise RunDirError(f"{self.root} was written by an incompatible run format ({fmt!r}, expected {_FORMAT})")
        elif self.root.exists() and any(self.root.iterdir()):
            raise RunDirError(
                f"{self.root} is not empty and is not a lego run directory; choose another --run-dir"
            )
        self.root.mkdir(parents=True, exist_ok=True)
        if not marker.exists():
            marker.write_text(json.dumps({"format": _FORMAT, "lego": __version__}))
        self.records: list[StageRecord] = []

    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def manifest(self, stage: str) -> dict | None:
        """The finished stage's manifest, or None (never run, interrupted, or torn: it reruns)."""
        return _read_json(self.stage_dir(stage) / "manifest.json") or None

    def run(
        self,
        stage: str,
        params: Any,
        inputs: dict[str, str],
        fn: Callable[[Path], list[str] | None],
        *,
        force: bool = False,
        resume: bool = False,
    ) -> StageRecord:
        """Run ``fn(stage_dir)`` unless a finished manifest with the same digest exists.

        `inputs` maps names to digests of what the stage reads (upstream `StageRecord.digest`s,
        `digest_files(...)` of input files). `fn` writes into the stage folder and returns the
        names of the outputs it wrote. Returns the stage's record (``skipped`` when reused).
        With `resume`, an interrupted run of the same digest keeps its folder (so `fn` can continue
        from its own checkpoints); otherwise the folder is emptied first.
        """
        digest = hashlib.sha256(
            (digest_params(params) + json.dumps(inputs, sort_keys=True) + __version__).encode()
        ).hexdigest()
        old = self.manifest(stage)
        if not force and old is not None and old.get("digest") == digest:
            rec = StageRecord(stage, digest, params, inputs, old.get("outputs", []), old.get("seconds", 0.0), True)
            self.records.append(rec)
            return rec
        folder = self.stage_dir(stage)
        pending = folder / "pending.json"
        keep = resume and old is None and pending.exists() and _read_json(pending).get("digest") == digest
        if folder.exists() and not keep:
            shutil.rmtree(folder)
        folder.mkdir(parents=True, exist_ok=True)
        pending.write_text(json.dumps({"digest": digest}))
        t0 = time.perf_counter()
        outputs = fn(folder) or []
        rec = StageRecord(stage, digest, params, inputs, list(outputs), time.perf_counter() - t0)
        tmp = folder / "manifest.json.tmp"
        tmp.write_text(json.dumps({
            "format": _FORMAT, "stage": stage, "digest": digest, "params": _jsonable(params),
            "inputs": inputs, "outputs": rec.outputs, "seconds": rec.seconds, "lego": __version__,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }, indent=1))
        os.replace(tmp, folder / "manifest.json")
        pending.unlink()
        self.records.append(rec)
        return rec
