"""lego_graph: a versioned database of hierarchical, language-grounded 3D scene graphs, and its
query engine. Never imports torch."""

__version__ = "0.1.0"
