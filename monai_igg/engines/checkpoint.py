"""Crash-safe checkpoint files: atomic writes, verified resume, and readable load errors.

- :func:`atomic_torch_save` writes any ``torch.save``-able object through a temporary file in the target
  folder and ``os.replace``, so a reader sees the old file or the complete new one, never a truncated one.
- :class:`AtomicCheckpointSaver` is MONAI's ``CheckpointSaver`` with ignite's atomic ``DiskSaver`` and a
  *deferred* removal of superseded files: ignite deletes the oldest file before it writes the new one, so
  a process killed during that write would otherwise keep no checkpoint at all with ``n_saved=1``.
- :func:`find_latest_checkpoint` returns the newest checkpoint of a folder that actually loads, and warns
  naming every newer file it had to skip.
- :func:`load_checkpoint_file` loads with ``weights_only=True`` and turns torch / zip / pickle errors into a
  ``ValueError`` that names the file and the cause.
"""

from __future__ import annotations

import logging
import os
import pickle
import re
import tempfile
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from ignite.handlers import DiskSaver
from monai.handlers import CheckpointSaver

__all__ = [
    "CHECKPOINT_EPOCH_PATTERN",
    "atomic_torch_save",
    "load_checkpoint_file",
    "checkpoint_candidates",
    "find_latest_checkpoint",
    "AtomicDiskSaver",
    "AtomicCheckpointSaver",
]

logger = logging.getLogger(__name__)

#: file names of interval checkpoints (``checkpoint_epoch=N.pt``, any prefix); group 1 is ``N``
CHECKPOINT_EPOCH_PATTERN = re.compile(r"epoch=(\d+)\.pt$")
_FINAL_PATTERN = re.compile(r"final.*\.pt$")


def _apply_umask(path: Path) -> None:
    # mkstemp creates 0600 files; give the result the permissions a plain open() would have
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj, path)`` through a temporary file in the same folder and an atomic rename.

    Args:
        obj: what to save.
        path: the destination; its folder is created when missing.

    Returns:
        the destination path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        _apply_umask(Path(tmp_name))
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def _unpickling_reason(error: Exception) -> str:
    """The specific cause inside torch's long ``weights_only`` refusal message."""
    boilerplate = ("weights only load failed", "please file an issue", "check the documentation")
    lines = [ln.strip() for ln in str(error).splitlines()]
    keep = [ln for ln in lines if ln and not ln.lower().startswith(boilerplate)]
    reason = " ".join(keep).replace("WeightsUnpickler error:", "").strip()
    return reason.rstrip(".") or type(error).__name__


def load_checkpoint_file(
    path: str | os.PathLike,
    map_location: str | torch.device | None = "cpu",
    required_keys: Sequence[str] = (),
    kind: str = "checkpoint",
) -> dict[str, Any]:
    """Load a ``.pt`` dictionary safely (``weights_only=True``) with errors that say what is wrong.

    Args:
        path: the file.
        map_location: as for ``torch.load``.
        required_keys: keys the dictionary must hold.
        kind: what the file is, for the messages (e.g. ``"stage-1 checkpoint"``, ``"latent cache"``).

    Returns:
        the loaded dictionary.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: ``path`` is a folder, is truncated or corrupt, holds objects that are not plain tensors and
            containers (a pickle payload is refused, never run), is not a dictionary, or lacks ``required_keys``.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{kind} file '{path}' does not exist.")
    if not path.is_file():
        raise ValueError(f"{kind} '{path}' is not a file.")
    try:
        state = torch.load(str(path), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise ValueError(
            f"{kind} '{path}' was refused by the safe loader (weights_only=True, so nothing in it was run): "
            f"{_unpickling_reason(e)}. The file is corrupt or holds more than tensors and plain containers."
        ) from e
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, AttributeError, IndexError) as e:
        size = path.stat().st_size
        # the first sentence names the cause; torch appends generic advice after it
        msg = str(e).strip().splitlines()[0].split(". ")[0].rstrip(".") if str(e).strip() else "no data"
        raise ValueError(
            f"{kind} '{path}' ({size} bytes) is truncated or corrupt and cannot be read "
            f"({type(e).__name__}: {msg})."
        ) from e
    if not isinstance(state, Mapping):
        raise ValueError(f"{kind} '{path}' holds a {type(state).__name__}, expected a dictionary.")
    missing = [k for k in required_keys if k not in state]
    if missing:
        raise ValueError(f"{kind} '{path}' lacks the entries {missing} (it has {sorted(map(str, state))}).")
    return dict(state)


def checkpoint_candidates(directory: str | os.PathLike | None) -> list[tuple[int, Path]]:
    """Interval checkpoints ``*epoch=N.pt`` of a folder as ``(N, path)``, newest first (no file is read).

    Args:
        directory: the folder (None or a missing folder: no candidates).

    Returns:
        the list, sorted by decreasing ``N`` (ties by name).
    """
    if directory is None or not Path(directory).is_dir():
        return []
    found = [
        (int(m.group(1)), p) for p in Path(directory).glob("*.pt") if (m := CHECKPOINT_EPOCH_PATTERN.search(p.name))
    ]
    return sorted(found, key=lambda item: (item[0], item[1].name), reverse=True)


def _complete_epoch(state: Mapping[str, Any]) -> int | None:
    """The trainer epoch of a checkpoint when it ended on an epoch boundary, else None."""
    trainer = state.get("trainer")
    if not isinstance(trainer, Mapping):
        return None
    length, iteration = trainer.get("epoch_length"), trainer.get("iteration")
    if isinstance(length, int) and length > 0 and isinstance(iteration, int) and iteration % length == 0:
        return iteration // length
    epoch = trainer.get("epoch")
    return epoch if isinstance(epoch, int) and iteration is None else None


def find_latest_checkpoint(
    directory: str | os.PathLike | None,
    include_final: bool = True,
    required_keys: Sequence[str] = (),
) -> Path | None:
    """The newest checkpoint in ``directory`` that loads; newer unreadable ones are skipped with a warning.

    Candidates are the interval checkpoints ``*epoch=N.pt`` by decreasing ``N`` and, with ``include_final``,
    a ``*final*.pt`` (MONAI's ``save_final``). The final file ranks by the epoch of the trainer state it
    holds (after an interval file of the same epoch); one written mid-epoch (on an exception) is used only
    when no interval file loads, as resuming inside an epoch would not repeat the uninterrupted run.

    Args:
        directory: the folder (None or missing: None).
        include_final: consider ``*final*.pt`` too.
        required_keys: entries a usable checkpoint must hold (e.g. ``("network", "trainer")``).

    Returns:
        the path, or None when no candidate loads (or there is none).
    """
    if directory is None or not Path(directory).is_dir():
        return None
    ordered: list[tuple[float, int, Path]] = [(float(n), 1, p) for n, p in checkpoint_candidates(directory)]
    skipped: list[str] = []
    loaded_final: Path | None = None
    if include_final:
        for p in sorted(Path(directory).glob("*.pt")):
            if not _FINAL_PATTERN.search(p.name) or CHECKPOINT_EPOCH_PATTERN.search(p.name):
                continue
            try:
                state = load_checkpoint_file(p, required_keys=required_keys)
            except ValueError as e:
                skipped.append(str(e))
                continue
            epoch = _complete_epoch(state)
            # priority 0 puts a final file after an interval file of the same epoch (same state, older rule)
            ordered.append((float(epoch) if epoch is not None else -1.0, 0, p))
            loaded_final = p
    ordered.sort(key=lambda item: (item[0], item[1]), reverse=True)
    choice: Path | None = None
    for _, _, p in ordered:
        if p == loaded_final:
            choice = p
            break
        try:
            load_checkpoint_file(p, required_keys=required_keys)
        except ValueError as e:
            skipped.append(str(e))
            continue
        choice = p
        break
    for reason in skipped:
        msg = f"skipping checkpoint: {reason}" + (f" Using '{choice}' instead." if choice is not None else "")
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
        logger.warning(msg)
    return choice


class AtomicDiskSaver(DiskSaver):
    """Ignite's ``DiskSaver(atomic=True)`` with MONAI's fixed-filename option and deferred removal.

    ``Checkpoint`` calls ``remove`` for a superseded file *before* it saves the new one; here the removal
    waits until the next save has completed, so an interrupted save leaves the previous file in place.

    Args:
        dirname: the checkpoint folder.
        filename: a fixed file name for every save (as MONAI's ``final_filename``), or None.
    """

    def __init__(self, dirname: str | os.PathLike, filename: str | None = None) -> None:
        super().__init__(dirname=dirname, atomic=True, create_dir=True, require_empty=False)
        self.filename = filename
        self._pending_removal: list[str] = []

    def __call__(self, checkpoint: Mapping, filename: str, metadata: Mapping | None = None) -> None:
        if self.filename is not None:
            filename = self.filename
        super().__call__(checkpoint=checkpoint, filename=filename, metadata=metadata)
        pending, self._pending_removal = self._pending_removal, []
        for old in pending:
            if old != filename:
                super().remove(old)

    def remove(self, filename: str) -> None:
        if self.filename is not None:
            filename = self.filename
        if (self.dirname / filename).exists():
            self._pending_removal.append(filename)


class AtomicCheckpointSaver(CheckpointSaver):
    """MONAI ``CheckpointSaver`` whose files are written atomically (same arguments).

    MONAI builds its ``DiskSaver`` with ``atomic=False`` (older ignite left atomic files readable by the
    owner only; ignite >= 0.4.x restores group/other read permission) and offers no option to change it,
    so the save handler of each of its ignite ``Checkpoint`` objects is replaced by :class:`AtomicDiskSaver`.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        for name in ("_final_checkpoint", "_key_metric_checkpoint", "_interval_checkpoint"):
            ckpt = getattr(self, name, None)
            if ckpt is None:
                continue
            old = ckpt.save_handler
            ckpt.save_handler = AtomicDiskSaver(old.dirname, filename=getattr(old, "filename", None))
