"""One resolver from a mask-source string to the per-view `MaskSet`s of a scene.

``masks_for_scene(record, source)`` returns one MaskSet per view of `record`, in view order, each of
the record's (downscaled) image size. Sources (the `--masks` option of `lego build` / `lego masks`):

- ``files`` — the scene's mask folder (`record.masks_dir`, else ``<scene>/masks``), any format of
  `lego.masks.files` (our `.npz`, SAM AMG JSON / PNG folders, LangSplat `_s.npy`, SAGA `.pt`);
  ``files:DIR`` reads another folder (relative paths are taken from the scene directory), e.g.
  ``files:sam_masks`` for SAGA or ``files:language_features`` for LangSplat.
- ``synthetic`` — the same folder, for scenes of the synthetic world only (they have `gt.json`; its
  simulated SAM wrote ``masks/<stem>.npz``). Refuses other scenes, so simulated masks are never
  mistaken for real ones.
- ``sam-onnx:DIR`` — SAM automatic mask generation on each view image (`lego.masks.sam_onnx`).
- ``classical`` — the Felzenszwalb fallback (`lego.masks.classical`), a weak stand-in for SAM.

Imported masks whose size differs from the view are resized with nearest neighbour (pixel centres),
provided their aspect ratio matches the view's up to one pixel of rounding per side (masks made at
the full image size for a downscaled record, or the reverse); otherwise they belong to another image
and are refused. SAGA's `.pt` masks are stored at 200x200 regardless of aspect and are always resized.

Computed sources (sam-onnx, classical) can cache their output in `cache_dir`: ``<stem>.npz`` plus a
``<stem>.json`` key (source, settings, model files' sizes and times, image file size and time). An
entry is reused only when its key matches exactly.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lego.errors import ConfigError, MaskError
from lego.masks.classical import ClassicalSettings, classical_masks
from lego.masks.files import MASK_FORMATS, find_view_file, read_view_masks
from lego.masks.maskset import GRANULARITY_NAMES, MaskSet
from lego.masks.sam_onnx import SamAmgSettings

if TYPE_CHECKING:
    from lego.scene.record import SceneRecord

__all__ = ["MaskSource", "parse_mask_source", "masks_for_scene", "check_mask_source", "masks_folder", "resize_nearest",
           "save_scene_masks", "SOURCE_HELP"]

SOURCE_HELP = "files | files:DIR | synthetic | sam-onnx:DIR | classical"
_KINDS = ("files", "synthetic", "sam-onnx", "classical")


@dataclass(frozen=True)
class MaskSource:
    kind: str  # "files" | "synthetic" | "sam-onnx" | "classical"
    path: Path | None = None  # the folder of files:DIR, the model directory of sam-onnx:DIR

    def __str__(self) -> str:
        return self.kind if self.path is None else f"{self.kind}:{self.path}"


def parse_mask_source(source: str | MaskSource) -> MaskSource:
    """Parse ``files``, ``files:DIR``, ``synthetic``, ``sam-onnx:DIR`` or ``classical``."""
    if isinstance(source, MaskSource):
        return source
    if not isinstance(source, str) or not source.strip():
        raise ConfigError(f"mask source must be one of {SOURCE_HELP}, got {source!r}")
    kind, sep, arg = source.strip().partition(":")
    if kind not in _KINDS:
        raise ConfigError(f"unknown mask source {source!r}; use {SOURCE_HELP}")
    if kind == "sam-onnx" and not arg:
        raise ConfigError("mask source sam-onnx needs the model directory: sam-onnx:DIR "
                          "(encoder.onnx, decoder.onnx, config.json; see `lego export-sam`)")
    if kind in ("synthetic", "classical") and sep:
        raise ConfigError(f"mask source {kind} takes no argument, got {source!r}")
    if sep and not arg:
        raise ConfigError(f"mask source {source!r} has an empty path after ':'")
    return MaskSource(kind, Path(arg) if arg else None)


def masks_folder(record: SceneRecord, source: MaskSource | None = None) -> Path:
    """The folder the files/synthetic sources read for `record`."""
    if source is not None and source.path is not None and source.kind == "files":
        return source.path if source.path.is_absolute() else Path(record.root) / source.path
    return Path(record.masks_dir) if record.masks_dir is not None else Path(record.root) / "masks"


def resize_nearest(ms: MaskSet, height: int, width: int) -> MaskSet:
    """Masks resized to ``[M, height, width]``, each output pixel taking the input pixel under its centre."""
    h, w = ms.shape
    if (h, w) == (height, width):
        return ms
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return MaskSet(ms.masks[:, rows][:, :, cols], ms.granularity, ms.scores)


def _view_stems(record: SceneRecord) -> list[str]:
    """Image stems of the views, the key that matches mask files to views (must be unique)."""
    stems = [Path(p).stem for p in record.image_paths]
    seen: dict[str, int] = {}
    for v, stem in enumerate(stems):
        if stem in seen:
            raise MaskError(f"views {record.cameras.names[seen[stem]]!r} and {record.cameras.names[v]!r} share the "
                            f"image stem {stem!r}; mask files are matched to views by stem, so rename one image")
        seen[stem] = v
    return stems


def _same_aspect(hw: tuple[int, int], view_hw: tuple[int, int]) -> bool:
    """Aspect ratios equal up to rounding each side of either size to whole pixels."""
    (h, w), (H, W) = hw, view_hw
    return abs(w * H - W * h) <= max(h, w) + max(H, W)


def masks_for_scene(record: SceneRecord, source: str | MaskSource, *, quiet: bool = False,
                    cache_dir: str | Path | None = None,
                    settings: SamAmgSettings | ClassicalSettings | None = None,
                    device: str = "cpu") -> list[MaskSet]:
    """One MaskSet per view of `record` (view order, view size), from `source` (see module docstring).

    `settings`: `SamAmgSettings` for sam-onnx, `ClassicalSettings` for classical (defaults when None).
    `device`: "cpu" or "cuda" for sam-onnx. `cache_dir`: where computed sources keep their output.
    """
    src = _checked_source(record, source)
    if src.kind in ("files", "synthetic"):
        if settings is not None:
            raise ConfigError(f"mask source {src} reads files and takes no settings")
        return _read_folder(record, src, quiet)
    if src.kind == "sam-onnx":
        from lego.masks.sam_onnx import SamOnnxMaskGenerator

        if settings is not None and not isinstance(settings, SamAmgSettings):
            raise ConfigError(f"mask source sam-onnx takes SamAmgSettings, got {type(settings).__name__}")
        generator = SamOnnxMaskGenerator(src.path, settings, device=device)
        model = {"config": generator.config.to_json(),
                 "files": _fingerprints(src.path / n for n in ("encoder.onnx", "decoder.onnx"))}
        return _compute(record, src, generator.generate, asdict(generator.settings), model, cache_dir, quiet)
    if settings is not None and not isinstance(settings, ClassicalSettings):
        raise ConfigError(f"mask source classical takes ClassicalSettings, got {type(settings).__name__}")
    s = settings if settings is not None else ClassicalSettings()
    from importlib.metadata import version

    return _compute(record, src, lambda image: classical_masks(image, s), asdict(s),
                    {"scikit-image": version("scikit-image")}, cache_dir, quiet)


def _checked_source(record: SceneRecord, source: str | MaskSource) -> MaskSource:
    src = parse_mask_source(source)
    if len(record) == 0:
        raise MaskError(f"scene {record.root} has no views to make masks for")
    if src.kind == "synthetic" and not (Path(record.root) / "gt.json").is_file():
        raise ConfigError(f"mask source 'synthetic' is only for scenes of the synthetic world (with gt.json); "
                          f"{record.root} has none: use --masks files, sam-onnx:DIR or classical")
    return src


def check_mask_source(record: SceneRecord, source: str | MaskSource) -> None:
    """Check what `masks_for_scene` will need before any work starts: every view's mask file read and
    fitted to its view (the format and the offending file named), at least one mask in all, or the SAM
    model directory's files."""
    src = _checked_source(record, source)
    if src.kind in ("files", "synthetic"):
        masksets = _read_folder(record, src, quiet=True)
        if not any(len(ms) for ms in masksets):
            raise MaskError(f"the mask files in {masks_folder(record, src)} hold no mask in any of the {len(masksets)} "
                            "views, so there is nothing to segment: compute them again (lego masks --source "
                            "sam-onnx:DIR or classical)")
    elif src.kind == "sam-onnx":
        from lego.masks.sam_onnx import check_model_dir

        check_model_dir(src.path)


def save_scene_masks(record: SceneRecord, masksets: list[MaskSet], out_dir: str | Path,
                     overlay_view: int = 0) -> dict:
    """Write ``out_dir/<stem>.npz`` per view and ``out_dir/overlay_<stem>.png`` of one view; a summary dict.

    The npz files are what the `files` source reads back, so `out_dir` can serve as a scene's
    ``masks/`` folder or as ``files:DIR``.
    """
    from lego.masks.overlay import save_overlay

    if len(masksets) != len(record):
        raise MaskError(f"{len(masksets)} mask sets for {len(record)} views")
    if not 0 <= overlay_view < len(record):
        raise ConfigError(f"overlay view {overlay_view} is out of range for {len(record)} views")
    stems = _view_stems(record)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    views = []
    for v, ms in enumerate(masksets):
        stem = stems[v]
        ms.save(out / f"{stem}.npz")
        counts = {GRANULARITY_NAMES[t]: int((ms.granularity == t).sum()) for t in (0, 1, 2, -1)}
        views.append({"view": record.cameras.names[v], "file": str(out / f"{stem}.npz"), "masks": len(ms),
                      "size": [ms.shape[1], ms.shape[0]], "by_granularity": counts})
    stem = stems[overlay_view]
    overlay = save_overlay(out / f"overlay_{stem}.png", record.image(overlay_view), masksets[overlay_view])
    return {"scene": str(record.root), "out": str(out), "views": views, "overlay": str(overlay),
            "total_masks": sum(len(ms) for ms in masksets)}


# -- files -----------------------------------------------------------------------------------------

def _read_folder(record: SceneRecord, src: MaskSource, quiet: bool) -> list[MaskSet]:
    folder = masks_folder(record, src)
    if not folder.is_dir():
        raise MaskError(f"scene {record.root} has no mask folder {folder}; put per-view masks there "
                        f"({', '.join(MASK_FORMATS.values())}) or use --masks sam-onnx:DIR or classical")
    stems = _view_stems(record)
    entries = [find_view_file(folder, stem) for stem in stems]
    missing = [stem for stem, e in zip(stems, entries) if e is None]
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise MaskError(f"no masks for {len(missing)} of {len(stems)} views in {folder}: {shown}; expected one of "
                        f"{', '.join(p.format(stem=missing[0]) for p in MASK_FORMATS.values())} per view")
    out = []
    for v in _progress(range(len(record)), f"reading masks ({src})", quiet):
        fmt, path = entries[v]
        W, H = record.cameras.size(v)
        ds = max(1, int(record.downscale))  # masks may be made at the full image size
        try:
            ms = read_view_masks(fmt, path, image_size=(H * ds, W * ds))
        except MaskError as exc:
            raise MaskError(f"masks of view '{stems[v]}' ({fmt} format): {exc}") from None
        out.append(_fit_to_view(ms, record, v, path, any_aspect=fmt == "saga"))
    return out


def _fit_to_view(ms: MaskSet, record: SceneRecord, v: int, path: Path, any_aspect: bool) -> MaskSet:
    W, H = record.cameras.size(v)
    if ms.shape == (H, W):
        return ms
    if not any_aspect and not _same_aspect(ms.shape, (H, W)):
        raise MaskError(f"masks in {path} are {ms.shape[1]}x{ms.shape[0]} (WxH) but view '{record.cameras.names[v]}' "
                        f"is {W}x{H}: the aspect ratios differ, so they belong to another image or crop")
    return resize_nearest(ms, H, W)


# -- computed sources ------------------------------------------------------------------------------

def _compute(record: SceneRecord, src: MaskSource, make, settings: dict, model: dict,
             cache_dir: str | Path | None, quiet: bool) -> list[MaskSet]:
    cache = Path(cache_dir) if cache_dir is not None else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256(json.dumps({"source": str(src), "settings": settings, "model": model},
                                    sort_keys=True, default=str).encode()).hexdigest()
    out = []
    for v in _progress(range(len(record)), f"computing masks ({src.kind})", quiet):
        W, H = record.cameras.size(v)
        image_path = Path(record.image_paths[v])
        entry = {"key": key, "image": _fingerprints([image_path])[0], "size": [H, W]}
        ms = _cached(cache, image_path.stem, entry) if cache is not None else None
        if ms is None:
            ms = make(record.image(v))
            if ms.shape != (H, W):
                raise MaskError(f"mask source {src} returned {ms.shape[1]}x{ms.shape[0]} masks for view "
                                f"'{record.cameras.names[v]}' of {W}x{H}")
            if cache is not None:
                _store(cache, image_path.stem, entry, ms)
        out.append(ms)
    return out


def _fingerprints(paths) -> list[dict]:
    out = []
    for p in paths:
        st = Path(p).stat()
        out.append({"path": str(Path(p).resolve()), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns})
    return out


def _cached(cache: Path, stem: str, entry: dict) -> MaskSet | None:
    key_file, data_file = cache / f"{stem}.json", cache / f"{stem}.npz"
    try:
        if json.loads(key_file.read_text()) != entry:
            return None
        ms = MaskSet.load(data_file)
    except (OSError, ValueError, zipfile.BadZipFile, MaskError):
        return None
    return ms if ms.shape == tuple(entry["size"]) else None


def _store(cache: Path, stem: str, entry: dict, ms: MaskSet) -> None:
    """Data first, key last (each by atomic rename), so a key file always describes complete data."""
    tmp = cache / f".{stem}.tmp.npz"
    ms.save(tmp)
    os.replace(tmp, cache / f"{stem}.npz")
    tmp_key = cache / f".{stem}.tmp.json"
    tmp_key.write_text(json.dumps(entry, sort_keys=True))
    os.replace(tmp_key, cache / f"{stem}.json")


def _progress(items: range, description: str, quiet: bool):
    """Iterate `items` with a rich progress bar on stderr (nothing when quiet, or when stderr is no terminal:
    a bar there would only leave blank lines, before an error's line among others)."""
    from rich.console import Console

    console = Console(stderr=True)
    if quiet or not console.is_terminal:
        yield from items
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task(description, total=len(items))
        for item in items:
            yield item
            bar.advance(task)
