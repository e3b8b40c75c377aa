"""Import per-view masks that other tools wrote: one file (or folder) per view, matched by image stem.

Formats, per view `<stem>` in one folder (exactly one per view; two formats for one view is an error):

| file | producer | granularity | scores |
|---|---|---|---|
| `<stem>.npz` | our `MaskSet.save` (also the synthetic world's simulated SAM) | as saved | as saved |
| `<stem>.json` | SAM AMG JSON (`scripts/amg.py --convert-to-rle`, or `SamAutomaticMaskGenerator.generate` dumped): a list of records, or an SA-1B style `{"annotations": [...]}`; `segmentation` is a COCO RLE with compressed (string) or uncompressed (list) counts, or a binary mask as nested lists | -1 (AMG does not record which multimask output a mask came from) | `predicted_iou` (1.0 when absent) |
| `<stem>/metadata.csv` + `<stem>/<id>.png` | SAM AMG PNG output (`scripts/amg.py` without `--convert-to-rle`) | -1 | `predicted_iou` column |
| `<stem>_s.npy` | LangSplat `preprocess.py` segmentation maps `[4, H, W]` | level `s` -> 2 subpart, `m` -> 1 part, `l` -> 0 whole, `default` -> -1 | 1.0 |
| `<stem>.pt` | SAGA `extract_segment_everything_masks.py`: tensor `[M, h, w]` of 0/1 | -1 | 1.0 |

Notes on the formats:
- LangSplat's map of a level holds, per pixel, the index of the mask covering it (-1 none), indices
  running on across the levels; masks of one level were painted in turn, so they are disjoint (later
  masks cover earlier ones). Level `default` is SAM's unsplit AMG output (the union of the three
  multimask outputs after NMS) and mostly repeats s/m/l, so it is read only when asked for.
- SAGA stores its masks resized to 200 x 200 whatever the image's aspect ratio; `lego.masks.sources`
  resizes them back (nearest neighbour), so a `.pt` file is exempt from the aspect-ratio check.
- Compressed COCO RLE strings are decoded here (`rle_string_to_counts`, the algorithm of
  pycocotools' `rleFrString`); no pycocotools needed.
- `stability_score` (JSON, PNG metadata) is read and checked; `min_stability_score` drops masks below it.

Every failure is a `MaskError` that names the file. Nothing is unpickled: `.npy`/`.npz` are read
with ``allow_pickle=False``, `.pt` with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import csv
import json
import warnings
import zipfile
from pathlib import Path

import numpy as np

from lego.errors import MaskError
from lego.masks.maskset import MaskSet, check_mask_size

__all__ = [
    "MASK_FORMATS",
    "LANGSPLAT_LEVELS",
    "rle_string_to_counts",
    "decode_coco_rle",
    "read_maskset_npz",
    "read_sam_json",
    "read_sam_png_folder",
    "read_langsplat_npy",
    "read_saga_pt",
    "find_view_file",
    "read_view_masks",
]

# format name -> how a view's entry is named in the folder
MASK_FORMATS = {
    "npz": "{stem}.npz",
    "sam-json": "{stem}.json",
    "sam-png": "{stem}/metadata.csv",
    "langsplat": "{stem}_s.npy",
    "saga": "{stem}.pt",
}
# LangSplat level (row of the `_s.npy` map) -> (row index, granularity tag)
LANGSPLAT_LEVELS = {"default": (0, -1), "s": (1, 2), "m": (2, 1), "l": (3, 0)}


# -- COCO RLE --------------------------------------------------------------------------------------

def rle_string_to_counts(s: str) -> list[int]:
    """Decode a compressed COCO RLE string into run lengths (pycocotools' `rleFrString`).

    Each count is a variable-length integer of 5-bit groups, least significant first, written as
    characters ``chr(48 + group)``; bit 0x20 of a group means "more groups follow" and bit 0x10 of the
    last group is the sign. From the fourth count on, the value stored is the difference to the
    count two places before.
    """
    counts: list[int] = []
    p = 0
    try:
        data = s.encode("ascii") if isinstance(s, str) else bytes(s)
    except UnicodeEncodeError as exc:
        raise MaskError(f"compressed RLE string has a non-ASCII character at {exc.start}") from None
    while p < len(data):
        x, k, more = 0, 0, True
        while more:
            if p >= len(data):
                raise MaskError("compressed RLE string ends inside a number")
            c = data[p] - 48
            if not 0 <= c < 64:
                raise MaskError(f"compressed RLE string has an invalid character {chr(data[p])!r} at {p}")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def decode_coco_rle(rle: dict, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """COCO RLE dict (``counts`` a list or a compressed string) -> bool ``[H, W]``; a size implausible for
    `image_size` ``(H, W)`` is refused before decoding."""
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        raise MaskError(f"malformed RLE mask; expected {{'size': [H, W], 'counts': ...}}, got {type(rle).__name__}")
    counts = rle["counts"]
    if isinstance(counts, (str, bytes)):
        counts = rle_string_to_counts(counts)
    return MaskSet.decode_rle({"size": rle["size"], "counts": counts}, image_size)


# -- per-format readers ----------------------------------------------------------------------------

def read_maskset_npz(path: str | Path, image_size: tuple[int, int] | None = None) -> MaskSet:
    """Our own MaskSet file (`MaskSet.save`), its stored shape checked against the
    image's size (`check_mask_size`)."""
    return MaskSet.load(path, image_size)


def _segmentation(seg, where: str, image_size: tuple[int, int] | None) -> np.ndarray:
    if isinstance(seg, dict):
        try:
            return decode_coco_rle(seg, image_size)
        except MaskError as exc:
            raise MaskError(f"{where}: {exc}") from None
    if isinstance(seg, list):
        try:
            arr = np.asarray(seg)
        except ValueError:
            arr = None
        if arr is not None and arr.ndim == 2 and arr.size and arr.dtype != object and np.isin(arr, (0, 1)).all():
            return arr.astype(bool)
        raise MaskError(f"{where}: a list segmentation must be a binary mask [H][W] of 0/1 "
                        f"(polygon segmentations are not supported)")
    raise MaskError(f"{where}: segmentation must be a COCO RLE dict or a binary mask, got {type(seg).__name__}")


def _score(record: dict, key: str, where: str) -> float:
    value = record.get(key, 1.0)
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise MaskError(f"{where}: {key} must be a number, got {value!r}") from None
    if not np.isfinite(value):
        raise MaskError(f"{where}: {key} is {value}")
    return value


def _stack(path: Path, masks: list[np.ndarray], gran, scores, size: tuple[int, int] | None) -> MaskSet:
    shapes = {m.shape for m in masks}
    if len(shapes) > 1:
        raise MaskError(f"{path}: masks of different sizes {sorted(shapes)}")
    if not masks:
        if size is None:
            raise MaskError(f"{path} holds no masks and no image size; write an empty list only with a size")
        return MaskSet.empty(*size)
    if size is not None and masks[0].shape != tuple(size):
        raise MaskError(f"{path}: masks are {masks[0].shape[1]}x{masks[0].shape[0]} but the file's image is "
                        f"{size[1]}x{size[0]} (WxH)")
    return MaskSet(np.stack(masks), np.asarray(gran, np.int8), np.asarray(scores, np.float32))


def _keep_stable(ms: MaskSet, stability: list[float], min_stability_score: float) -> MaskSet:
    if min_stability_score <= 0 or not len(ms):
        return ms
    return ms.select(np.asarray(stability) >= min_stability_score)


def read_sam_json(path: str | Path, *, min_stability_score: float = 0.0,
                  image_size: tuple[int, int] | None = None) -> MaskSet:
    """SAM automatic-mask-generator JSON: records with `segmentation`, `predicted_iou`, `stability_score`."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:  # ValueError: JSON, huge ints
        raise MaskError(f"cannot read SAM mask JSON {path}: {exc}") from None
    size = None
    if isinstance(raw, dict) and isinstance(raw.get("annotations"), list):
        image = raw.get("image") if isinstance(raw.get("image"), dict) else {}
        if "height" in image and "width" in image:
            try:
                size = (int(image["height"]), int(image["width"]))
            except (TypeError, ValueError, OverflowError):
                raise MaskError(f"{path}: image height and width must be integers, got "
                                f"{image['height']!r} and {image['width']!r}") from None
            check_mask_size(*size, image_size, str(path))
        raw = raw["annotations"]
    if not isinstance(raw, list):
        raise MaskError(f"{path}: expected a list of SAM mask records (or {{'annotations': [...]}}), "
                        f"got {type(raw).__name__}")
    masks, scores, stability = [], [], []
    for i, rec in enumerate(raw):
        where = f"{path}, record {i}"
        if not isinstance(rec, dict) or "segmentation" not in rec:
            raise MaskError(f"{where}: a SAM mask record is an object with a 'segmentation' field")
        masks.append(_segmentation(rec["segmentation"], where, image_size))
        scores.append(_score(rec, "predicted_iou", where))
        stability.append(_score(rec, "stability_score", where))
    ms = _stack(path, masks, [-1] * len(masks), scores, size)
    return _keep_stable(ms, stability, min_stability_score)


def read_sam_png_folder(folder: str | Path, *, min_stability_score: float = 0.0,
                        image_size: tuple[int, int] | None = None) -> MaskSet:
    """SAM's `scripts/amg.py` PNG output: `metadata.csv` (id, area, ..., predicted_iou, stability_score)
    and one `<id>.png` (0 / 255) per mask."""
    from PIL import Image, UnidentifiedImageError

    folder = Path(folder)
    meta = folder / "metadata.csv"
    try:
        with open(meta, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise MaskError(f"cannot read SAM mask metadata {meta}: {exc}") from None
    masks, scores, stability = [], [], []
    for line, row in enumerate(rows, start=2):
        where = f"{meta}, line {line}"
        ident = (row.get("id") or "").strip()
        if not ident:
            raise MaskError(f"{where}: no 'id' (SAM's metadata.csv starts with id,area,bbox_x0,...)")
        png = folder / f"{ident}.png"
        try:
            with Image.open(png) as im:
                check_mask_size(im.height, im.width, image_size, str(png))
                masks.append(np.asarray(im.convert("L")) > 127)
        except FileNotFoundError:
            raise MaskError(f"{png} is listed in {meta} but missing") from None
        except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as exc:
            raise MaskError(f"cannot read mask image {png}: {exc}") from None
        scores.append(_score(row, "predicted_iou", where))
        stability.append(_score(row, "stability_score", where))
    ms = _stack(folder, masks, [-1] * len(masks), scores, None)
    return _keep_stable(ms, stability, min_stability_score)


def _npy_header(path: Path, what: str) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of a ``.npy`` file from its header, checked against the file's size before any array
    of that shape is allocated."""
    try:
        with open(path, "rb") as fh:
            if fh.read(6) != b"\x93NUMPY":
                kind = "a .npz archive" if path.read_bytes()[:2] == b"PK" else "not a .npy array"
                raise MaskError(f"{path} is {kind}: a {what} is one .npy array (numpy.save)")
            fh.seek(0)
            fmt = np.lib.format
            version = fmt.read_magic(fh)
            header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, _, dtype = header(fh)
            start = fh.tell()
    except MaskError:
        raise
    except Exception as exc:  # numpy's header parser (a safe literal_eval) fails in many ways on junk
        raise MaskError(f"cannot read {what} {path}: its .npy header is damaged ({type(exc).__name__})") from None
    size = path.stat().st_size - start
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if dtype.hasobject or need != size:
        raise MaskError(f"{path}: its header claims a {dtype} array of shape {list(shape)} ({need:,} bytes), the file "
                        f"holds {size:,} bytes of data: it is damaged")
    return shape, dtype


def read_langsplat_npy(path: str | Path, levels: tuple[str, ...] = ("s", "m", "l"),
                       image_size: tuple[int, int] | None = None) -> MaskSet:
    """LangSplat `<stem>_s.npy` segmentation maps ``[4, H, W]`` (rows default, s, m, l; -1 = no mask)."""
    path = Path(path)
    bad = [lv for lv in levels if lv not in LANGSPLAT_LEVELS]
    if bad:
        raise MaskError(f"unknown LangSplat level(s) {bad}; choose from {list(LANGSPLAT_LEVELS)}")
    shape, _ = _npy_header(path, "LangSplat segmentation map")
    if len(shape) != 3 or shape[0] != 4:
        raise MaskError(f"{path}: a LangSplat map is [4, H, W] (default, s, m, l), got shape {shape}")
    check_mask_size(shape[1], shape[2], image_size, str(path))
    try:
        maps = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise MaskError(f"cannot read LangSplat segmentation map {path}: {exc}") from None
    if not np.issubdtype(maps.dtype, np.number) or np.iscomplexobj(maps) or not np.isfinite(maps).all() \
            or (maps != np.round(maps)).any() or (maps < -1).any():
        raise MaskError(f"{path}: a LangSplat map holds mask indices (integers >= -1)")
    maps = maps.astype(np.int64)
    masks, gran = [], []
    for lv in levels:
        row, tag = LANGSPLAT_LEVELS[lv]
        level = maps[row]
        for ident in np.unique(level[level >= 0]):
            masks.append(level == ident)
            gran.append(tag)
    H, W = maps.shape[1:]
    if not masks:
        return MaskSet.empty(H, W)
    return MaskSet(np.stack(masks), np.asarray(gran, np.int8), np.ones(len(masks), np.float32))


def read_saga_pt(path: str | Path) -> MaskSet:
    """SAGA `sam_masks/<stem>.pt`: a tensor ``[M, h, w]`` of 0/1 (float) or bool, read with weights_only."""
    import pickle

    import torch

    path = Path(path)
    try:
        with warnings.catch_warnings():  # torch's notes on pickle protocols are no concern of a plain tensor
            warnings.simplefilter("ignore")
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError, EOFError, pickle.UnpicklingError, KeyError, TypeError,
            AttributeError, IndexError, UnicodeDecodeError, MemoryError, OverflowError, zipfile.BadZipFile) as exc:
        # torch's own advice (rerun with weights_only=False, i.e. run the file's code) is never passed on
        text = str(exc)
        reason = "it holds more than plain tensors" if "weights" in text.lower() else text.split("\n")[0]
        raise MaskError(f"cannot read SAGA mask tensor {path}: {reason}; only a file of one plain tensor "
                        "(torch.save(masks)) is read, nothing in it is run") from None
    if not isinstance(obj, torch.Tensor) or obj.ndim != 3:
        what = f"a tensor of shape {tuple(obj.shape)}" if isinstance(obj, torch.Tensor) else type(obj).__name__
        raise MaskError(f"{path}: SAGA masks are one tensor [M, H, W], got {what}")
    if obj.is_complex():
        raise MaskError(f"{path}: SAGA masks are a float or bool tensor of 0/1, got {obj.dtype}")
    check_mask_size(int(obj.shape[1]), int(obj.shape[2]), None, str(path))
    arr = obj.detach().to(torch.float32).numpy()
    if not np.isin(arr, (0.0, 1.0)).all():
        raise MaskError(f"{path}: SAGA masks must hold only 0 and 1")
    M = arr.shape[0]
    return MaskSet(arr > 0.5, np.full(M, -1, np.int8), np.ones(M, np.float32))


# -- folder lookup ---------------------------------------------------------------------------------

def find_view_file(folder: Path, stem: str) -> tuple[str, Path] | None:
    """(format, path) of the one mask entry for image `stem` in `folder`; None when there is none.

    Tries the full stem first, then the part before the first dot (LangSplat and SAGA name their
    files ``name.split('.')[0]``). Raises `MaskError` when one view has entries in two formats.
    """
    keys = [stem] + ([stem.split(".")[0]] if "." in stem else [])
    for key in keys:
        found = []
        for fmt, pattern in MASK_FORMATS.items():
            candidate = folder / pattern.format(stem=key)
            if candidate.is_file():
                found.append((fmt, candidate.parent if fmt == "sam-png" else candidate))
        if len(found) > 1:
            names = ", ".join(str(p.relative_to(folder)) for _, p in found)
            raise MaskError(f"view '{stem}' has masks in more than one format in {folder} ({names}); keep one")
        if found:
            return found[0]
    return None


def read_view_masks(fmt: str, path: Path, *, langsplat_levels: tuple[str, ...] = ("s", "m", "l"),
                    min_stability_score: float = 0.0, image_size: tuple[int, int] | None = None) -> MaskSet:
    """Read one view's masks in format `fmt` (a key of `MASK_FORMATS`); errors always name the file.
    `image_size` ``(H, W)``: the view's full image size, which bounds the masks' size before they
    are read (`check_mask_size`; SAGA's fixed 200x200 is exempt)."""
    readers = {
        "npz": lambda: read_maskset_npz(path, image_size),
        "sam-json": lambda: read_sam_json(path, min_stability_score=min_stability_score, image_size=image_size),
        "sam-png": lambda: read_sam_png_folder(path, min_stability_score=min_stability_score, image_size=image_size),
        "langsplat": lambda: read_langsplat_npy(path, langsplat_levels, image_size),
        "saga": lambda: read_saga_pt(path),
    }
    if fmt not in readers:
        raise MaskError(f"unknown mask format {fmt!r}; known: {list(MASK_FORMATS)}")
    try:
        return readers[fmt]()
    except MaskError as exc:
        if str(path) in str(exc):
            raise
        raise MaskError(f"{path}: {exc}") from None
