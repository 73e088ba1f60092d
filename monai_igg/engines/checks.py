"""Pre-flight checks that the bundle configs run in ``initialize``: fail before any training, naming the input.

:func:`check_output_dir` (the output folder can be written), :func:`check_files_exist`,
:func:`check_datalist` (every file named by every split of a datalist exists) and
:func:`check_checkpoint_config` (a weights file was trained with the configuration that built the network).
"""

from __future__ import annotations

import json
import logging
import os
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from monai.config import PathLike

__all__ = [
    "check_output_dir",
    "check_files_exist",
    "check_datalist",
    "check_checkpoint_config",
]

logger = logging.getLogger(__name__)


def check_output_dir(path: PathLike, name: str = "output_dir") -> str:
    """Create ``path`` if needed and prove that files can be written into it.

    Args:
        path: the folder.
        name: the config key, for the message.

    Returns:
        ``str(path)``.

    Raises:
        PermissionError: the folder cannot be created or written; the message names it.
    """
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".write_test_{os.getpid()}_{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise PermissionError(
            f"no write access to the output directory {name}='{p}' ({type(e).__name__}: {e}); "
            f"choose a writable folder with --{name} DIR."
        ) from e
    return str(p)


def check_files_exist(*paths: PathLike, hint: str = "") -> list[str]:
    """Raise ``FileNotFoundError`` naming the first missing file (``hint`` says how to make it)."""
    for p in paths:
        if not Path(p).is_file():
            raise FileNotFoundError(f"required file '{p}' does not exist{'; ' + hint if hint else ''}.")
    return [str(p) for p in paths]


def check_datalist(
    datalist: PathLike,
    data_list_keys: Sequence[str] = ("training", "validation", "test"),
    required_keys: Sequence[str] = ("training",),
    task: str | None = None,
) -> str:
    """Validate a datalist before anything runs: every listed split, every entry, every file.

    Args:
        datalist: the JSON file.
        data_list_keys: the splits to check when present.
        required_keys: splits that must be present and non-empty.
        task: ``"brain"`` / ``"plant"`` (None: the file's ``task``).

    Returns:
        ``str(datalist)``.

    Raises:
        FileNotFoundError: the datalist or a file it names is missing (the message names the file and
            the entry).
        ValueError: invalid JSON, a missing required split, an invalid entry.
    """
    from monai_igg.data.datalist import load_longitudinal_datalist

    path = Path(datalist)
    if not path.is_file():
        raise FileNotFoundError(f"datalist '{path}' does not exist; set --datalist to a datalist JSON file.")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"datalist '{path}' is not valid JSON: {e}") from e
    for key in data_list_keys:
        if key not in doc:
            if key in required_keys:
                lists = [k for k, v in doc.items() if isinstance(v, list)]
                raise ValueError(f"datalist '{path}' has no {key!r} list; lists present: {lists}.")
            continue
        entries = load_longitudinal_datalist(path, data_list_key=key, task=task, check_files=True)
        if key in required_keys and not entries:
            raise ValueError(f"datalist '{path}': the {key!r} list is empty.")
    return str(path)


def check_checkpoint_config(path: PathLike, network: Any, name: str = "network_def") -> str:
    """Check that the ``config`` stored in a weights file equals the ``config`` of the network built to load it.

    The bundles build their networks from config values (``network_def``, ``autoencoder_def``) and load the
    weights with MONAI's ``CheckpointLoader``; a file trained with other values (e.g. with ``quick.json``)
    would fail there with a list of tensor shapes. This check names the values that differ instead.

    Args:
        path: a file written by :func:`monai_igg.engines.bundle.export_autoencoder` /
            :func:`~monai_igg.engines.bundle.export_diffusion` (``{"config", "network"}``).
        network: the network built from the bundle config (it has a ``config`` dict).
        name: the config key of ``network``, for the message.

    Returns:
        ``str(path)``.

    Raises:
        ValueError: the file has no ``config`` entry, or its values differ from the network's (the message
            names the file and every differing key with both values).
    """
    from monai_igg.engines.checkpoint import load_checkpoint_file

    state = load_checkpoint_file(path, map_location="cpu", kind=f"{name} weights")
    saved = state.get("config")
    if not isinstance(saved, Mapping):
        raise ValueError(f"'{path}' has no 'config' entry: it was not written by the bundle's training.")
    built = dict(network.config)
    keys = sorted(set(saved) | set(built))
    diff = [f"{k}: file {saved.get(k)!r}, config {built.get(k)!r}" for k in keys if saved.get(k) != built.get(k)]
    if diff:
        raise ValueError(
            f"the weights in '{path}' were trained with other {name} values than the config builds ("
            + "; ".join(diff)
            + "). Run with the config files they were trained with (for the shipped weights: add quick.json), "
            "or point --ckpt_dir at weights trained with this config."
        )
    return str(path)
