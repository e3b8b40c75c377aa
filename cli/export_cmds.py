"""`lego export-clip` (an open_clip CLIP model) and `lego export-minilm` (the shipped MiniLM sentence model)
-> the ONNX model directories the query side reads without torch."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lego_cli._common import JsonOpt, QuietOpt, err_console, print_json

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    @app.command("export-clip")
    def export_clip_cmd(
        out: Annotated[Path, typer.Option("--out", help="Model directory to write (e.g. $LEGO_MODELS/<name>).")],
        model: Annotated[str, typer.Option("--model", help="open_clip model name.")] = "ViT-B-16",
        pretrained: Annotated[str, typer.Option(
            "--pretrained", help="open_clip pretrained tag; 'none' for random weights.")] = "laion2b_s34b_b88k",
        name: Annotated[str | None, typer.Option(
            "--name", help="Model name recorded in model ids (default: MODEL-PRETRAINED).")] = None,
        force: Annotated[bool, typer.Option("--force", help="Replace model files already in --out.")] = False,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Export a CLIP model with open_clip to ONNX: image.onnx, text.onnx, tokenizer.json, config.json.

        Needs open_clip and the weights (pip install 'lego-toolkit[export]'). Use the result with
        `--encoder clip-onnx:DIR`; put it at $LEGO_MODELS/<name> so queries anywhere can find it.
        """
        from lego.language.export import export_clip
        from lego_graph.clip_onnx import read_config

        tag = None if pretrained.lower() == "none" else pretrained
        path = export_clip(model, tag, out, name=name, force=force)
        cfg = read_config(path)
        summary = {"model_dir": str(path), "model_id": f"clip-onnx:{cfg.name}", "embed_dim": cfg.embed_dim,
                   "image_size": cfg.image_size, "context_length": cfg.context_length}
        if json_out:
            print_json(summary)
        elif not quiet:
            err_console().print(f"exported {model} ({tag or 'random weights'}) to {path}: model id "
                                f"{summary['model_id']}, {cfg.embed_dim} dimensions")

    @app.command("export-minilm")
    def export_minilm_cmd(
        out: Annotated[Path | None, typer.Option(
            "--out", help="Model directory to write (default: <first of $LEGO_MODELS or ~/.cache/lego/models>/"
                          "all-MiniLM-L6-v2, where queries find it).")] = None,
        force: Annotated[bool, typer.Option("--force", help="Replace model files already in --out.")] = False,
        json_out: JsonOpt = False,
        quiet: QuietOpt = False,
    ) -> None:
        """Export the shipped all-MiniLM-L6-v2 sentence model to ONNX, checked against sentence-transformers.

        Queries of graphs embedded with `synthetic-minilm` (the demo's) then encode text with
        onnxruntime, without torch: `lego-query` starts in a fraction of a second instead of seconds.
        """
        from lego.language.export import export_minilm
        from lego_graph.minilm_onnx import MiniLMOnnxEncoder

        path = export_minilm(out, force=force)
        summary = {"model_dir": str(path), "model_id": "synthetic-minilm", "dim": MiniLMOnnxEncoder(path).dim}
        if json_out:
            print_json(summary)
        elif not quiet:
            err_console().print(f"exported all-MiniLM-L6-v2 to {path} ({summary['dim']} dimensions): queries of "
                                "synthetic-minilm graphs now run without torch", markup=False, highlight=False)
