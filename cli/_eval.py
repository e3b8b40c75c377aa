"""The `lego eval` command group; each evaluation module adds its command to `eval_app`."""

from __future__ import annotations

from lego_cli._common import new_app

eval_app = new_app("Measure the stages on synthetic scenes with ground truth (levels, segments, queries) and on LERF-OVS labels.")
