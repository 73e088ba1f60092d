"""Multi-GPU helpers of the ``multi_gpu_train.json`` overlays: only what ``ignite.distributed`` lacks.

Rank and world size come from ``ignite.distributed`` (``idist.get_rank()``, ``idist.get_world_size()``, which
also work without a process group). Here: the ``torchrun`` device (:func:`distributed_device`), process-group
set-up from the ``torchrun`` environment with ignite's lazily built model synchronised on every rank
(:func:`init_distributed`, :func:`destroy_distributed`), rank-0-first execution of cache-writing steps that
stops every rank when rank 0 fails (:func:`rank_zero_first`), and WARNING-level logs on ranks > 0
(:func:`quiet_other_ranks`).
"""

from __future__ import annotations

import datetime
import logging
import os
from typing import Any, Callable

import ignite.distributed as idist
import torch

__all__ = [
    "distributed_device",
    "init_distributed",
    "destroy_distributed",
    "rank_zero_first",
    "quiet_other_ranks",
]

logger = logging.getLogger(__name__)


def distributed_device() -> torch.device:
    """``cuda:LOCAL_RANK`` when CUDA is available (``torchrun`` sets ``LOCAL_RANK``), else ``cpu``."""
    if torch.cuda.is_available():
        return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    return torch.device("cpu")


def init_distributed(backend: str | None = None, timeout_minutes: float = 30.0) -> str:
    """Initialise the default process group from the ``torchrun`` environment (idempotent).

    Args:
        backend: ``"nccl"`` / ``"gloo"``; None picks ``nccl`` when CUDA is available, else ``gloo``.
        timeout_minutes: collective timeout.

    Returns:
        the backend in use.

    Raises:
        RuntimeError: the ``torchrun`` variables (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``) are missing.
    """
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return str(torch.distributed.get_backend())
    missing = [k for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise RuntimeError(
            f"multi_gpu_train.json needs a torchrun launch (environment variables {missing} are not set): "
            'torchrun --nproc_per_node=N -m monai.bundle run training --config_file "[...]".'
        )
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(distributed_device())
    torch.distributed.init_process_group(backend=backend, timeout=datetime.timedelta(minutes=timeout_minutes))
    # ignite builds its distributed model lazily with a collective; a rank-0-only handler (CheckpointSaver)
    # would otherwise trigger it on rank 0 alone and deadlock. Build it now, on every rank.
    import ignite.distributed as idist

    idist.sync()
    return backend


def destroy_distributed() -> None:
    """Destroy the default process group if there is one."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def rank_zero_first(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """Run ``fn`` on rank 0 first, then on the other ranks (which then find its cached results).

    Without a process group this is just ``fn(*args, **kwargs)``. ignite's ``idist.one_rank_first`` does the
    ordering but leaves the other ranks to run ``fn`` after rank 0 failed; here rank 0 broadcasts whether it
    succeeded, its error is re-raised there, and the other ranks raise a ``RuntimeError`` that points to it
    instead of repeating the failing work.
    """
    if idist.get_world_size() < 2:
        return fn(*args, **kwargs)
    if idist.get_rank() == 0:
        error: BaseException | None = None
        try:
            out = fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - re-raised below, after releasing the others
            error, out = e, None
        failed = idist.broadcast(torch.tensor([int(error is not None)]), src=0)
        if error is not None:
            raise error
        return out
    failed = idist.broadcast(torch.tensor([0]), src=0)
    if int(failed.item()):
        name = getattr(fn, "__qualname__", repr(fn))
        raise RuntimeError(f"{name} failed on rank 0 (see its log); rank {idist.get_rank()} stops as well.")
    return fn(*args, **kwargs)


def quiet_other_ranks(level: int = logging.WARNING) -> int:
    """Ranks > 0 log at ``level`` (default WARNING) so that a multi-GPU run prints one progress log.

    Returns:
        this process's rank.
    """
    rank = idist.get_rank()
    if rank > 0:
        logging.getLogger().setLevel(level)
        for name in ("ignite", "monai", "monai_igg"):
            logging.getLogger(name).setLevel(level)
    return rank
