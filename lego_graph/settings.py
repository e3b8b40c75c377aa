"""Settings of the query engine (`lego_graph.query`), as one dataclass: its defaults are the defaults of
`flat`, `beam_search` and `query`. The trainer's settings table (`lego.config`) references it as
the ``query`` stage, so ``--set query.beam=16`` reaches it; this module imports neither the trainer
nor torch."""

from __future__ import annotations

from dataclasses import dataclass

from lego_graph.errors import QueryError

__all__ = ["QuerySettings"]


@dataclass(frozen=True)
class QuerySettings:
    """Knobs of flat retrieval (Supp B) and of Chain-of-Retrieval (Supp A.3)."""

    beam: int = 8  # beam width K of the chain search (the paper gives none; lego_graph.query docstring)
    descend: int = 1  # hops a hier step may go straight down or up (1: the paper's one hop)
    flat_levels: int = 3  # flat retrieval searches the top this many levels (Supp B: three)
    ratio: float = 0.9  # flat retrieval keeps the nodes of the best level with S >= ratio * S_max (Supp B)
    rel: bool = False  # True: a typed relation steps only through the graph's rel edges of its type (docs/query.md)

    def validate(self) -> None:
        for name in ("beam", "descend", "flat_levels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise QueryError(f"QuerySettings.{name} must be an integer >= 1, got {v!r}")
        if isinstance(self.ratio, bool) or not isinstance(self.ratio, (int, float)) or not 0 < self.ratio <= 1:
            raise QueryError(f"QuerySettings.ratio must be in (0, 1], got {self.ratio!r}")

    def options(self) -> dict:
        """These settings as keyword arguments of `lego_graph.query.query` (``flat_levels`` goes to
        ``levels=`` of a flat query only: for a chain, ``levels`` restricts its entry nodes)."""
        return {"beam": self.beam, "descend": self.descend, "ratio": self.ratio, "rel": self.rel}
