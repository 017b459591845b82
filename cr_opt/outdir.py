"""The output folder of ``cr-opt solve``: checked before any work, cleaned of stale files after it.

A folder is refused at once when it cannot be written (a parent that is a file, a read-only folder), so a
long solve is never lost at the end. A folder that holds other things is refused unless ``overwrite``:
an earlier ``cr-opt`` output (its ``trajectories.json`` is a cr-trajectories/1 file) may be reused. After a
solve, the files of an earlier output that this one did not rewrite are removed, so that no stale figure
lies beside new trajectories; files that are not cr-opt outputs are never touched.
"""

from __future__ import annotations

import fnmatch
import json
import os
import tempfile
from pathlib import Path

# every file name that cr-opt solve writes
OUTPUT_PATTERNS = ("trajectories.json", "summary.txt", "error.log", "progressive_car*.png", "snapshots.png",
                   "profiles.png", "clearance.png", "animation.gif")


class OutputDirError(ValueError):
    """The output folder cannot be used; the message names it and the fix."""


def is_output_file(name: str) -> bool:
    return any(fnmatch.fnmatch(name, p) for p in OUTPUT_PATTERNS)


def is_earlier_output(folder: Path) -> bool:
    try:
        return json.loads((folder / "trajectories.json").read_text()).get("format") == "cr-trajectories/1"
    except (OSError, ValueError, AttributeError):
        return False


def _writable(folder: Path) -> bool:
    """Can a file be created in ``folder``? (A real attempt: os.access is wrong for root and some mounts.)"""
    try:
        fd, name = tempfile.mkstemp(prefix=".cr-opt-probe-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True


def prepare(out: Path, overwrite: bool = False) -> Path:
    """Check ``out`` and create it; raises OutputDirError naming the problem and the fix."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"-o {out}: exists and is not a folder (fix: give a folder path)")
    anc = out
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise OutputDirError(f"-o {out}: {anc} is a file, so the folder cannot be created (fix: choose another "
                             "path)")
    if not _writable(anc):
        raise OutputDirError(f"-o {out}: {anc} is not writable (fix: choose a folder you can write to, or "
                             "change its permissions)")
    if out.exists():
        others = [p.name for p in out.iterdir() if not p.name.startswith(".")]
        if others and not overwrite and not is_earlier_output(out):
            raise OutputDirError(f"-o {out}: the folder is not empty and is not an earlier cr-opt output (it holds "
                                 f"{', '.join(sorted(others)[:3])}{', ...' if len(others) > 3 else ''}; fix: "
                                 "give an empty or new folder, or --overwrite to write into it anyway)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputDirError(f"-o {out}: cannot create the folder: {e.strerror} (fix: choose another path)") from None
    return out


def remove_stale(out: Path, written: list[Path]) -> list[str]:
    """Remove the cr-opt output files in ``out`` that this solve did not write; returns their names."""
    keep = {Path(p).resolve() for p in written}
    removed = []
    for p in sorted(Path(out).iterdir()):
        if p.is_file() and is_output_file(p.name) and p.resolve() not in keep:
            p.unlink()
            removed.append(p.name)
    return removed
