"""The typed parameters of the service's operations, shared by the HTTP routes and the MCP tools.

Each is an ``Annotated`` type with its bounds and description, so FastAPI's OpenAPI schema and the
MCP tools' JSON-Schema inputs say the same thing and reject the same bad input before any work.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from lego_graph.settings import QuerySettings

__all__ = ["Ref", "NodeId", "Kind", "Hops", "Level", "MaxTokens", "Around", "Text", "Flat", "Parser", "Beam", "Levels",
           "Top", "Descend", "Ratio", "Model", "AllScenes", "QueryRequest"]

Ref = Annotated[str | None, Field(
    description="A version: an id, a tag, latest, scene@latest or scene@tag (default: latest).")]
NodeId = Annotated[int, Field(ge=0, description="A node id of the version.")]
Kind = Annotated[str | None, Field(description="Edge kind, one of lego_graph.model.EDGE_KINDS (default: every kind).")]
Hops = Annotated[int, Field(ge=0, le=16, description="How many edges away from `around` nodes are kept.")]
Level = Annotated[int | None, Field(ge=1, description="Keep levels 1..K (1 = coarsest).")]
MaxTokens = Annotated[int | None, Field(ge=1, description="Token budget (characters / 4) of the summary.")]
Around = Annotated[int | None, Field(ge=0, description="Keep only the neighbourhood of this node.")]


Text = Annotated[str, Field(min_length=1, max_length=2000,
                            description="The query, e.g. 'the handle of the mug on the box'.")]
Flat = Annotated[bool, Field(description="Flat retrieval of the whole text (Supp B).")]
Parser = Annotated[str, Field(description="Query parser: rules (offline), openai or a plugin.")]
Beam = Annotated[int, Field(ge=1, le=256, description="Beam width K of the chain search.")]
Levels = Annotated[list[int] | None, Field(
    description="Levels to search (flat: default the top three; chain: the entry nodes, default all).")]
Top = Annotated[int | None, Field(ge=1, le=1000,
                                  description="Flat: plain top-N instead of the ratio rule; chain: at most N paths.")]
Descend = Annotated[int, Field(ge=1, le=16, description="Hier steps reach D levels down or up.")]
Ratio = Annotated[float, Field(gt=0, le=1, description="Flat: keep nodes with S >= ratio * S_max.")]
Model = Annotated[str | None, Field(description="Embedding model id, when the version has several.")]
AllScenes = Annotated[bool, Field(description="Search the latest version of every scene (no ref): answers per "
                                              "scene, the scene with the best-scored answer first.")]


class QueryRequest(BaseModel):
    """A text query and its options (those of `lego-query query`)."""

    model_config = ConfigDict(extra="forbid")

    text: Text
    ref: Ref = None
    flat: Flat = False
    parser: Parser = "rules"
    beam: Beam = QuerySettings.beam
    levels: Levels = None
    top: Top = None
    descend: Descend = QuerySettings.descend
    ratio: Ratio = QuerySettings.ratio
    model: Model = None
    all_scenes: AllScenes = False
