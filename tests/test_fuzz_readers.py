"""Every reader of a file a user hands the project, fuzzed: a valid file of each format (written by
`input_files`) is mutated by hypothesis (bytes flipped, the file cut short, junk inserted, numbers
overwritten with huge or negative ones; for JSON formats a value anywhere swapped for another type
or an extreme number) and read. The reader must return a result or raise the project's own error
(`LegoError` / `LegoGraphError`): no other exception, no numpy ``RuntimeWarning``, at most
`MEMORY_BOUND` bytes traced and `DEADLINE_MS` per example.

The default run tries `EXAMPLES` derandomised examples per format (a few seconds each); the ``slow``
variant tries `SLOW_EXAMPLES` random ones: ``python -m pytest tests/test_fuzz_readers.py -m slow``.
"""

from __future__ import annotations

import json
import shutil
import struct
import tracemalloc
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from input_files import SIZE, gaussians, masks_of, ngp_scene, write_colmap_model, write_masks

from lego.errors import LegoError
from lego_graph.errors import LegoGraphError

EXAMPLES = 25
SLOW_EXAMPLES = 1000
DEADLINE_MS = 3000
MEMORY_BOUND = 256 << 20
IMAGE_HW = (SIZE[1], SIZE[0])

_INTERESTING = [struct.pack("<i", -1), struct.pack("<i", 2**31 - 1), struct.pack("<q", -(2**63)),
                struct.pack("<Q", 2**64 - 1), struct.pack("<d", 1e308), struct.pack("<d", -1e308),
                struct.pack("<f", 3e38), struct.pack("<d", float("nan")), struct.pack("<Q", 10**12), b"\0" * 8]


@st.composite
def mutated_bytes(draw, original: bytes) -> bytes:
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "truncate", "insert", "number"]))
        pos = draw(st.integers(0, len(data)))
        if kind == "flip" and data:
            data[min(pos, len(data) - 1)] ^= draw(st.integers(1, 255))
        elif kind == "truncate":
            del data[pos:]
        elif kind == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        else:
            value = draw(st.sampled_from(_INTERESTING))
            data[pos:pos + len(value)] = value
    return bytes(data)


_ODD_VALUES = st.one_of(
    st.none(), st.booleans(), st.sampled_from([0, -1, 10**6, -(10**6), 10**12, 2**63, -(2**64), 10**30]),
    st.sampled_from([1e308, -1e308, 1e-320, float("inf"), float("nan"), 0.5]),
    st.text(max_size=8), st.sampled_from(["é", "\x00", "../../etc", "ñ" * 50]),
    st.just([]), st.just({}), st.just({"a": [1, {"b": None}]}), st.lists(st.integers(-5, 5), max_size=4),
)


def _paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated_json(draw, original: bytes) -> bytes:
    doc = json.loads(original)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = doc
        for key in path[:-1]:
            parent = parent[key]
        parent[path[-1]] = draw(_ODD_VALUES)
    return json.dumps(doc).encode()


def mutations(original: bytes, is_json: bool = False):
    return st.one_of(mutated_bytes(original), mutated_json(original)) if is_json else mutated_bytes(original)


def read_within_bounds(read) -> None:
    """`read()` gives a result or the project's error, within `MEMORY_BOUND`, with no RuntimeWarning."""
    tracemalloc.start()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            try:
                read()
            except (LegoError, LegoGraphError):
                pass
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= MEMORY_BOUND, f"reading traced {peak:,} bytes"


# -- the formats: (make the valid files in a folder -> the file to mutate, read the folder) -------------

def _ply(folder: Path) -> Path:
    from lego.scene.ply import write_ply

    write_ply(folder / "field.ply", gaussians(20))
    return folder / "field.ply"


def _read_ply(folder: Path) -> None:
    from lego.scene.ply import read_ply

    read_ply(folder / "field.ply")


def _transforms(folder: Path) -> Path:
    ngp_scene(folder)
    return folder / "transforms.json"


def _colmap_text(name: str):
    def make(folder: Path) -> Path:
        write_colmap_model(folder, "OPENCV", binary=False)
        return folder / "sparse" / "0" / name
    return make


def _colmap_binary(name: str):
    def make(folder: Path) -> Path:
        write_colmap_model(folder, "OPENCV", binary=True)
        return folder / "sparse" / "0" / name
    return make


def _read_scene(folder: Path) -> None:
    from lego.scene.loaders import load_scene

    record = load_scene(folder)
    for v in range(len(record)):
        record.image(v)


def _masks(fmt: str, inner: str | None = None):
    def make(folder: Path) -> Path:
        path = write_masks(folder, "view", fmt, masks_of())
        return path / inner if inner else path
    return make


def _read_masks(fmt: str):
    def read(folder: Path) -> None:
        from lego.masks.files import find_view_file, read_view_masks

        found = find_view_file(folder, "view")
        if found is not None:
            read_view_masks(found[0], found[1], image_size=IMAGE_HW)
    return read


def _graph_json(folder: Path) -> Path:
    from graph_helpers import table_graph

    from lego_graph.export import to_json

    (folder / "g.json").write_text(to_json(table_graph(), scene="kitchen", with_embeddings=True, with_members=True))
    return folder / "g.json"


def _read_graph_json(folder: Path) -> None:
    from lego_graph.export import read_json

    read_json(folder / "g.json")


def _database(folder: Path) -> Path:
    from graph_helpers import table_graph

    from lego_graph import store

    with store.open(folder / "g.db", create=True) as db:
        db.commit("kitchen", table_graph(), "one")
        db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return folder / "g.db"


def _read_database(folder: Path) -> None:
    from lego_graph import store

    with store.open(folder / "g.db", readonly=True) as db:
        for version in db.versions():
            graph = db.checkout(version.id)
            if version.models:
                db.index(version.id, next(iter(version.models)), graph=graph)


FORMATS = {  # name -> (make, read, is_json)
    "ply": (_ply, _read_ply, False),
    "transforms.json": (_transforms, _read_scene, True),
    "colmap-cameras.txt": (_colmap_text("cameras.txt"), _read_scene, False),
    "colmap-images.txt": (_colmap_text("images.txt"), _read_scene, False),
    "colmap-points3D.txt": (_colmap_text("points3D.txt"), _read_scene, False),
    "colmap-cameras.bin": (_colmap_binary("cameras.bin"), _read_scene, False),
    "colmap-images.bin": (_colmap_binary("images.bin"), _read_scene, False),
    "colmap-points3D.bin": (_colmap_binary("points3D.bin"), _read_scene, False),
    "sam-json": (_masks("sam-json"), _read_masks("sam-json"), True),
    "sam-png-metadata": (_masks("sam-png", "metadata.csv"), _read_masks("sam-png"), False),
    "sam-png-image": (_masks("sam-png", "1.png"), _read_masks("sam-png"), False),
    "langsplat-npy": (_masks("langsplat"), _read_masks("langsplat"), False),
    "saga-pt": (_masks("saga"), _read_masks("saga"), False),
    "maskset-npz": (_masks("npz"), _read_masks("npz"), False),
    "graph-json": (_graph_json, _read_graph_json, True),
    "database": (_database, _read_database, False),
}


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """name -> (folder of valid files, the file to mutate relative to it, its bytes)."""
    out = {}
    for name, (make, read, _) in FORMATS.items():
        folder = tmp_path_factory.mktemp(name.replace(".", "-"))
        path = make(folder)
        read(folder)  # the valid file reads
        out[name] = (folder, path.relative_to(folder), path.read_bytes())
    return out


def _fuzz(name: str, originals, tmp_path_factory, examples: int, derandomize: bool) -> None:
    folder, rel, original = originals[name]
    _, read, is_json = FORMATS[name]
    work = tmp_path_factory.mktemp("fuzz")
    case = work / "case"

    @settings(max_examples=examples, deadline=DEADLINE_MS, derandomize=derandomize, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(data=mutations(original, is_json))
    def check(data: bytes) -> None:
        if case.exists():
            shutil.rmtree(case)
        shutil.copytree(folder, case)
        (case / rel).write_bytes(data)
        read_within_bounds(lambda: read(case))

    check()


@pytest.mark.parametrize("name", list(FORMATS))
def test_a_mutated_file_reads_or_is_refused(name, originals, tmp_path_factory):
    _fuzz(name, originals, tmp_path_factory, EXAMPLES, derandomize=True)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(FORMATS))
def test_many_mutated_files_read_or_are_refused(name, originals, tmp_path_factory):
    _fuzz(name, originals, tmp_path_factory, SLOW_EXAMPLES, derandomize=False)


def test_the_overflowing_numbers_of_a_field_and_a_scene_warn_nothing(tmp_path):
    """Values beyond float32 in a PLY and a transforms.json are refused without numpy's overflow lines."""
    from lego.scene.ply import read_ply

    path = _ply(tmp_path)
    original = path.read_bytes()
    start = original.index(b"end_header\n") + len(b"end_header\n")
    names = [line.split()[-1] for line in original[:start].decode().splitlines() if line.startswith("property float")]

    def with_values(values: dict[str, float]) -> None:  # the first vertex's properties set to `values`
        data = bytearray(original)
        for name, value in values.items():
            data[start + 4 * names.index(name):start + 4 * names.index(name) + 4] = struct.pack("<f", value)
        path.write_bytes(bytes(data))

    with_values({"opacity": -3e38, "rot_0": 3e38, "rot_1": 3e38})  # opacity exactly 0, a huge but sound rotation
    read_within_bounds(lambda: read_ply(path))
    assert read_ply(path).opacities[0] == 0
    with_values({"scale_2": 3e38})  # exp(3e38): a size past float32
    with warnings.catch_warnings(), pytest.raises(LegoError, match="log-scale"):
        warnings.simplefilter("error", RuntimeWarning)
        read_ply(path)
    scene = tmp_path / "scene"
    _transforms(scene)
    doc = json.loads((scene / "transforms.json").read_text())
    doc["frames"][0]["transform_matrix"][0][3] = 1e300
    (scene / "transforms.json").write_text(json.dumps(doc))
    read_within_bounds(lambda: _read_scene(scene))
    doc["frames"][0]["file_path"] = {"a": 1}  # an object where a string belongs
    (scene / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(LegoError, match="file_path"):
        _read_scene(scene)
