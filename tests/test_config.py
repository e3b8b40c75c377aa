"""The settings table (`lego.config`): every field documented, every deviation in `DEVIATIONS`, the
paper preset derived from it, typed ``--set`` overrides, and the generated docs page."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

import lego.config as config
from lego.config import DEVIATIONS, STAGES, Settings, paper, parse_override, resolve
from lego.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SETTINGS_CLASSES = [cls for _, cls in STAGES.values()] + [config.FitConfig]


def _field_lines(cls) -> dict[str, str]:
    """``{field: its source line}`` of a dataclass's fields."""
    source = textwrap.dedent(inspect.getsource(cls))
    lines = source.splitlines()
    body = ast.parse(source).body[0].body
    return {node.target.id: lines[node.lineno - 1] for node in body if isinstance(node, ast.AnnAssign)}


def _flat(settings: Settings) -> dict[str, object]:
    """``{"stage.field": value}`` of every settable field."""
    out = {}
    for stage in STAGES:
        obj = config._stage_object(settings, stage)
        for name in config.settable_fields(stage):
            out[f"{stage}.{name}"] = getattr(obj, name)
    return out


@pytest.mark.parametrize("cls", SETTINGS_CLASSES, ids=lambda c: c.__name__)
def test_every_field_has_a_one_line_comment(cls):
    lines = _field_lines(cls)
    assert set(lines) == {f.name for f in dataclasses.fields(cls)}
    undocumented = [name for name, line in lines.items() if not re.search(r"#\s*\S", line)]
    assert not undocumented, f"{cls.__name__} fields without a comment: {undocumented}"


def test_every_row_names_a_field_whose_paper_value_differs_and_is_valid():
    seen = set()
    defaults = Settings()
    for row in DEVIATIONS:
        assert row.stage in STAGES and row.field in config.settable_fields(row.stage), row
        assert (row.stage, row.field) not in seen, f"two rows for {row.stage}.{row.field}"
        seen.add((row.stage, row.field))
        assert getattr(config._stage_object(defaults, row.stage), row.field) != row.paper, row
        assert row.principle.endswith(".") and row.principle.count(". ") == 0, row.principle  # one sentence
        assert row.figure and re.search(r"\d", row.figure), row  # a measured figure
        where, _, section = row.doc.partition(", ")
        assert (ROOT / where).exists(), row.doc
        if where.startswith("docs/"):  # the row's own section of its stage's page
            assert section in _deviation_headings(ROOT / where), row.doc
    paper().validate()


def test_paper_differs_from_the_defaults_exactly_in_the_rows_fields():
    default, literal = _flat(Settings()), _flat(paper())
    changed = {key for key in default if default[key] != literal[key]}
    assert changed == {f"{row.stage}.{row.field}" for row in DEVIATIONS}
    assert paper().record() == {"preset": "paper", "overrides": []}
    assert Settings().record() == {"preset": "default", "overrides": []}


def _commented_deviations() -> set[str]:
    """``stage.field`` of every field whose comment calls it a deviation."""
    out = set()
    for stage, (_, cls) in STAGES.items():
        for name, line in _field_lines(cls).items():
            if "deviation" in line.split("#", 1)[-1].lower() and name in config.settable_fields(stage):
                out.add(f"{stage}.{name}")
    return out


def _docstring_deviations() -> set[str]:
    """Fields named by a deviation of a stage's module docstring: the first ``field`` after a
    ``*Deviation*`` marker, and that of each bullet of a "Deviations" list."""
    import lego.features
    import lego.graph
    import lego.indicator
    import lego.language.grounding
    import lego.levels
    import lego.segment

    modules = {"levels": lego.levels, "features": lego.features, "tree": lego.segment,
               "grounding": lego.language.grounding, "graph": lego.graph}
    fields_of = {stage: set(config.settable_fields(stage)) for stage in modules}
    aliases = {"complete_first": "complete_views_first", "min_iou": "min_crop_iou"}  # the functions' names
    out = set()
    for stage, module in modules.items():
        bullets = re.split(r"\n(?=- )", module.__doc__)
        in_list = False
        for bullet in bullets:
            if re.match(r"Deviations\b", bullet.split("\n\n")[-1]) or "\nDeviations (" in bullet:
                in_list = True
                continue
            if not bullet.startswith("- "):
                in_list = False
            if "*Deviation*" in bullet or (in_list and bullet.startswith("- ")):
                text = bullet.split("*Deviation*", 1)[-1]  # the names after the marker
                names = [aliases.get(n, n) for n in re.findall(r"``(\w+)", text)]
                named = [n for n in names if n in fields_of[stage]]
                assert named, f"a deviation of {module.__name__} names no field: {bullet[:80]!r}"
                out.add(f"{stage}.{named[0]}")
    return out


# the docs page of each stage (docs/README.md lists them) -> the stages whose deviations it describes
STAGE_PAGES = {"levels.md": ("levels",), "features.md": ("features",), "tree.md": ("tree",),
               "graph.md": ("grounding", "graph"), "query.md": ("query",)}
_HEADING = re.compile(r"^#+ (Deviation: .*?) \(`(\w+)`\)", re.M)


def _deviation_headings(page: Path) -> dict[str, str]:
    """``{"Deviation: title": field}`` of a page's "Deviation: title (`field`)" headings."""
    return {m.group(1): m.group(2) for m in _HEADING.finditer(page.read_text())}


def _docs_deviations() -> set[str]:
    """``stage.field`` of every "Deviation: ... (`field`)" heading of the stage pages."""
    out = set()
    for page, stages in STAGE_PAGES.items():
        text = (ROOT / "docs" / page).read_text()
        assert len(_deviation_headings(ROOT / "docs" / page)) == len(re.findall(r"^#+ Deviation:", text, re.M)), \
            f"docs/{page}: a Deviation heading without its (`field`)"
        for name in _deviation_headings(ROOT / "docs" / page).values():
            owners = [s for s in stages if name in config.settable_fields(s)]
            assert owners, f"docs/{page}: no field {name!r} in {stages}"
            out.update(f"{s}.{name}" for s in owners)
    return out


def test_every_deviation_switch_has_its_row():
    rows = {f"{row.stage}.{row.field}" for row in DEVIATIONS}
    assert _commented_deviations() == rows
    assert _docstring_deviations() <= rows, _docstring_deviations() - rows
    assert _docs_deviations() == rows, _docs_deviations() ^ rows  # each row described on its stage's page
    assert len(_docstring_deviations()) >= 15  # the scan finds the lists it is meant to read


def test_overrides_are_parsed_by_the_field_type():
    assert parse_override("levels.view_stacking=false") == ("levels", "view_stacking", False)
    assert parse_override("levels.min-points=9") == ("levels", "min_points", 9)
    assert parse_override("tree.min_samples=none") == ("tree", "min_samples", None)
    assert parse_override("tree.min_samples=7") == ("tree", "min_samples", 7)
    assert parse_override("grounding.crop_background=0,0.5,1") == ("grounding", "crop_background", (0.0, 0.5, 1.0))
    assert parse_override("build.vocabulary=mug, teapot") == ("build", "vocabulary", ["mug", "teapot"])
    assert parse_override("build.masks=files:x=y") == ("build", "masks", "files:x=y")
    assert parse_override("query.ratio=0.8") == ("query", "ratio", 0.8)


@pytest.mark.parametrize("item, message", [
    ("view_stacking=false", "expected STAGE.FIELD=VALUE with STAGE one of build, levels"),
    ("levels.view_stacking", "expected STAGE.FIELD=VALUE"),
    ("bogus.x=1", "unknown stage 'bogus' here; valid stages: build, levels, features, tree, grounding, graph, query"),
    ("levels.bogus=1", "levels has no field 'bogus'; valid fields: lift, erosion_radius"),
    ("build.levels=1", "build has no field 'levels'"),  # a stage is set field by field
    ("build.preset=paper", "build has no field 'preset'"),  # a record, set by --paper
    ("levels.view_stacking=maybe", "levels.view_stacking takes true or false"),
    ("levels.min_points=2.5", "levels.min_points takes an integer"),
    ("levels.bin_width=nan", "levels.bin_width takes a finite number"),
    ("grounding.crop_background=1,1", "takes 3 comma-separated values"),
])
def test_a_bad_override_names_what_is_valid(item, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        resolve(False, [item])


def test_resolve_applies_the_preset_then_adjust_then_the_overrides_in_order():
    s = resolve(True, ["levels.view_stacking=true", "levels.min_points=5", "levels.min_points=6"],
                adjust=lambda o: o.with_train_seed(3))
    assert s.build.levels.view_stacking is True and s.build.levels.consensus_level is False
    assert s.build.levels.min_points == 6 and s.build.features.seed == 3 == s.build.tree.seed
    assert s.record() == {"preset": "paper", "overrides": ["levels.view_stacking=true", "levels.min_points=5",
                                                           "levels.min_points=6"]}
    assert Settings().build.levels.min_points == 8  # the defaults are not changed in place
    with pytest.raises(ConfigError, match="valid stages: levels$"):
        resolve(False, ["tree.seed=1"], ("levels",))
    with pytest.raises(ConfigError, match=r"min_points must be an integer >= 2.*--set levels.min_points=1"):
        resolve(False, ["levels.min_points=1"])


def test_one_count_of_levels():
    assert Settings().build.levels.max_levels == config.MAX_LEVELS == Settings().build.features.n_levels
    with pytest.raises(ConfigError, match=r"levels.max_levels \(8\) must be at most features.n_levels \(4\)"):
        resolve(False, ["features.n_levels=4"])
    assert resolve(False, ["features.n_levels=4", "levels.max_levels=4"]).build.features.n_levels == 4


def test_the_docs_table_is_up_to_date():
    page = ROOT / "docs" / "deviations.md"
    assert page.read_text() == config.deviations_markdown(), (
        "docs/deviations.md is stale: run `python -m lego.config --write docs/deviations.md`")
    text = config.deviations_markdown()
    assert all(f"`{row.field}`" in text for row in DEVIATIONS)
    assert "| levels | `view_stacking` | `false` | `true` |" in text


def test_the_cli_refuses_a_bad_key_before_any_work(tmp_path):
    from lego_cli.lego import app

    runner = CliRunner()
    for args, message in [
        (["build", str(tmp_path / "scene"), "--run-dir", str(tmp_path / "run"), "--set", "query.beam=2"],
         "valid stages: build, levels, features, tree, grounding, graph"),
        (["demo", "--out", str(tmp_path / "demo"), "--set", "tree.small_part_min=x"], "takes an integer"),
        (["eval", "scene", str(tmp_path), "--set", "levels.min_points=3"], "valid stages: query"),
        (["eval", "levels", str(tmp_path), "--paper", "--set", "levels.nope=1"], "valid fields: lift"),
    ]:
        r = runner.invoke(app, args)
        assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output, (args, r.output)
    assert not any(tmp_path.iterdir())


def test_the_query_settings_are_the_query_engines_defaults():
    from lego_graph import query as q
    from lego_graph.settings import QuerySettings

    s = QuerySettings()
    assert inspect.signature(q.beam_search).parameters["beam"].default == s.beam
    assert inspect.signature(q.query).parameters["descend"].default == s.descend
    assert inspect.signature(q.flat).parameters["levels"].default == s.flat_levels
    assert inspect.signature(q.query).parameters["ratio"].default == s.ratio
    with pytest.raises(Exception, match="beam must be an integer >= 1"):
        resolve(False, ["query.beam=0"])
