"""`lego`: the trainer's command line (synth, render, inspect, fit, build, batch, demo, eval, ...).

Each command group lives in its own module with a ``register(app)`` function; this file only joins
them.
"""

from __future__ import annotations

import os

from lego_cli._common import new_app

app = new_app("LEGO trainer: multi-view images -> leveled, language-grounded 3D scene graph.")

# One line per command module: `from lego_cli import <module>; <module>.register(app)`; evaluation
# commands register on `eval_app` instead.
from lego_cli._eval import eval_app  # noqa: E402

app.add_typer(eval_app, name="eval")
from lego_cli import synth_cmds; synth_cmds.register(app)  # noqa: E402, E702
from lego_cli import build_cmds; build_cmds.register(app)  # noqa: E402, E702
from lego_cli import batch_cmds; batch_cmds.register(app)  # noqa: E402, E702
from lego_cli import fit_cmds; fit_cmds.register(app)  # noqa: E402, E702
from lego_cli import demo_cmds; demo_cmds.register(app)  # noqa: E402, E702
from lego_cli import eval_levels; eval_levels.register(eval_app)  # noqa: E402, E702
from lego_cli import eval_segments; eval_segments.register(eval_app)  # noqa: E402, E702
from lego_cli import eval_scene; eval_scene.register(eval_app)  # noqa: E402, E702
from lego_cli import eval_lerf; eval_lerf.register(eval_app)  # noqa: E402, E702
from lego_cli import scene_cmds; scene_cmds.register(app)  # noqa: E402, E702
from lego_cli import mask_cmds; mask_cmds.register(app)  # noqa: E402, E702
from lego_cli import export_cmds; export_cmds.register(app)  # noqa: E402, E702
from lego_cli import view_cmds; view_cmds.register(app)  # noqa: E402, E702
from lego_cli import export_ply_cmds; export_ply_cmds.register(app)  # noqa: E402, E702


def main() -> None:
    # GNU OpenMP spins idle threads by default; on a busy machine that slows small torch ops 10x.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    app()


if __name__ == "__main__":
    main()
