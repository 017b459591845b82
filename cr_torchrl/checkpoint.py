"""Atomic checkpoints of a training run.

A checkpoint (``kind: cr-checkpoint/1``) holds everything ``resume=`` needs: the Q-network and its target,
the optimiser, the filled part of the replay buffer and its write position, the frame / agent-step /
update counters, the running episode metrics, the RNG states and the composed config. It is written to a
temporary file in the same folder and moved over the old one with ``os.replace``, so a crash mid-write
never leaves a broken ``last.pt``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from cr_opt.atomic import atomic_write

CHECKPOINT_KIND = "cr-checkpoint/1"


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    return atomic_write(path, lambda f: torch.save(obj, f))


def checkpoint_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints" / "last.pt"


def find_checkpoint(resume: str | Path) -> Path:
    """``resume=`` takes a run directory (its checkpoints/last.pt) or a checkpoint file."""
    p = Path(resume)
    if p.is_file():
        return p
    cand = checkpoint_path(p)
    if cand.exists():
        return cand
    raise FileNotFoundError(f"resume={resume}: no checkpoint at {cand} (give a run directory or a .pt file)")


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    data = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(data, dict) or data.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path}: not a {CHECKPOINT_KIND} checkpoint")
    return data
