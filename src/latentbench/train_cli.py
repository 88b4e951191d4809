"""`latentbench train METHOD`: train one estimator on a dataset and save a checkpoint.

Each trainer module registers its subcommand here; the commands share the conventions of the
DESIGN (progress, checkpoint each epoch written atomically, --resume, --device, weights-only
loading).
"""

from __future__ import annotations

__all__: list[str] = []
