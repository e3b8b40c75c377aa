"""LEGO: leveled language Gaussian splatting (the trainer).

Importing `lego` is cheap and does not import torch: `lego.errors` is used by the query-side CLI.
Import the stage modules you need (`lego.levels`, `lego.features`, ...).
"""

__version__ = "0.1.0"
