"""pytest runs the notebooks of this folder through nbmake with their quick parameters.

The kernels are subprocesses of pytest and inherit its environment: ``IGG_TUTORIAL_QUICK=1`` makes every notebook's
parameters cell choose the small sizes and epochs, and one intra-op thread per kernel is faster for these tiny
tensors (and fairer to the other tests) than several.
"""

from __future__ import annotations

import os

os.environ["IGG_TUTORIAL_QUICK"] = "1"
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
