"""Checkpoints and policy files of a training run: written atomically, read with errors that name the file.

A checkpoint (``kind: cr-checkpoint/2``, ``<run dir>/checkpoints/last.pt``) holds the composed config, the
resolved scenario, the policy records (the current Q-network and the best evaluated one) and
``state``: the :class:`cr_torchrl.train.TrainState` dataclass, each stateful object saved through its
own ``state_dict`` (the replay buffer included). Every file is written to a temporary file in the same
folder and moved over the old one (``cr_opt.atomic``), so a crash mid-write never leaves a broken file;
a file that is broken anyway (a full disk, a copy cut short) is reported by :func:`read_torch_file` as
one line naming it and the fix.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from cr_opt.atomic import atomic_write
from cr_opt.errors import InputError

CHECKPOINT_KIND = "cr-checkpoint/2"
OLD_CHECKPOINT_KINDS = ("cr-checkpoint/1",)  # cr-rollout still reads their policy; resume= does not
POLICY_KIND = "cr-policy/1"


class CheckpointError(InputError):
    """A missing, unreadable or wrong checkpoint / policy file: ``"<file>: <field>: <problem> (fix: ...)"``."""


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    return atomic_write(path, lambda f: torch.save(obj, f))


def checkpoint_path(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints" / "last.pt"


def read_torch_file(path: str | Path, kinds: tuple[str, ...], fix: str) -> dict[str, Any]:
    """Load a file this project wrote with ``torch.save`` and check its ``kind``; any failure is a
    :class:`CheckpointError` naming the file (a truncated or corrupt file included)."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(str(p), "<file>", "no such file", fix)
    try:
        data = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - zip, pickle and EOF errors all mean the same to the user
        first = (str(e).strip().splitlines() or [""])[0].split(". ")[0][:160]  # torch's first sentence
        raise CheckpointError(str(p), "<file>", f"unreadable, corrupt or truncated ({type(e).__name__}"
                              f"{': ' + first if first else ''})", fix) from e
    if not isinstance(data, dict) or data.get("kind") not in kinds:
        kind = data.get("kind") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(str(p), "kind", f"not a {' or '.join(kinds)} file (kind {kind!r})", fix)
    return data


def find_checkpoint(resume: str | Path) -> Path:
    """``resume=`` takes a run directory (its checkpoints/last.pt) or a checkpoint file."""
    p = Path(resume)
    fix = "give a cr-train run directory (it holds checkpoints/last.pt) or a checkpoint file"
    if p.is_file():
        return p
    if not p.exists():
        raise CheckpointError(f"resume={resume}", "<path>", "no such file or directory", fix)
    cand = checkpoint_path(p)
    if not cand.exists():
        raise CheckpointError(f"resume={resume}", "<path>", f"no checkpoint at {cand}", fix)
    return cand


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint ``resume=`` can continue from."""
    data = read_torch_file(path, (CHECKPOINT_KIND, *OLD_CHECKPOINT_KINDS),
                           "resume from another copy, or start a new run (cr-rollout still reads policy.pt)")
    if data["kind"] != CHECKPOINT_KIND:
        raise CheckpointError(str(path), "kind", f"{data['kind']} was written by an older cr-train; resume= needs "
                              f"{CHECKPOINT_KIND}", "start a new run (cr-rollout still reads this checkpoint's policy)")
    return data
