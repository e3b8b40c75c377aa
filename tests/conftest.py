"""Test session set-up: the sentence encoder and Hugging Face never reach for the network.

Shared helpers live in `tests/_support.py` (import them as `from _support import ...`), not here:
several folders have their own conftest.py, so `import conftest` would be ambiguous.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# GNU OpenMP spins waiting threads by default, which makes small torch ops far slower on a busy machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
