"""Sharding the DP's states across processes with torch.distributed (issue 14).

The paper notes that the estimation at the states of one stage is independent. The core functions
that loop over a stage's states (``meta.successive_dp``, the MAML and adaptation steps,
``game.fse_dp``) take a ``parallel`` object and call ``parallel.map(fn, n)``: ``fn(lo, hi)``
computes rows lo..hi-1 of the stage and returns a tuple of tensors with that leading dimension.

* :data:`LOCAL` (one process, the default): ``fn(0, n)``, nothing else; plain ``python train.py``
  never creates a process group.
* :class:`Sharded` (``torchrun``): each rank computes its contiguous shard of the n rows and
  ``all_gather`` assembles the whole stage on every rank before the next one. Every rank holds
  the same data and draws the same batches from the same seeded generator, so all ranks stay
  identical; only rank 0 writes files.

The core never asks for the rank: the training loop and the commands create the object at the
edge (:func:`from_environment`). Every process must call the sharded functions in the same order
with the same inputs (a loop over a ``set`` of names, whose order differs between processes, would
pair one rank's shard of one problem with another rank's shard of another: iterate in a fixed order).
"""
from __future__ import annotations

import math
import os
import re
import time

import torch


class Local:
    """One process: ``map`` computes everything here."""

    rank = 0
    world_size = 1
    comm_seconds = 0.0

    @property
    def is_writer(self) -> bool:
        """True on the process that writes files, logs and the progress bar."""
        return self.rank == 0

    def map(self, fn, n: int):
        return fn(0, n)

    def any(self, flag: bool) -> bool:
        """True if ``flag`` is True on any process (here: this one)."""
        return bool(flag)

    def barrier(self) -> None:
        pass


LOCAL = Local()


class Sharded(Local):
    """The rows of a stage split in contiguous shards over the ranks of the default process group."""

    def __init__(self, device: torch.device = torch.device("cpu")):
        import torch.distributed as dist
        self.dist = dist
        self.device = device
        """Where the small flags of :meth:`any` live (NCCL takes CUDA tensors only)."""
        self.rank, self.world_size = dist.get_rank(), dist.get_world_size()
        self.comm_seconds = 0.0
        """Seconds spent in collectives (all_gather, all_reduce) so far."""
        self.broken = False
        """True once a collective failed (a process died): :func:`shutdown` then does not wait for the others."""

    def _collective(self, collective, *args, **kw):
        t0 = time.perf_counter()
        try:
            collective(*args, **kw)
        except Exception:
            self.broken = True
            raise
        finally:
            self.comm_seconds += time.perf_counter() - t0

    def bounds(self, n: int, rank: int) -> tuple:
        """Rows lo..hi-1 of n owned by ``rank``: contiguous shards of ceil(n / world_size)."""
        chunk = math.ceil(n / self.world_size)
        lo = min(rank * chunk, n)
        return lo, min(lo + chunk, n)

    def map(self, fn, n: int):
        lo, hi = self.bounds(n, self.rank)
        if lo < hi:
            out = fn(lo, hi)
        else:  # more ranks than rows: compute one row for the shapes and keep none
            out = tuple(o[:0] for o in fn(n - 1, n))
        return tuple(self._gather(o, n) for o in out)

    def _gather(self, x: torch.Tensor, n: int) -> torch.Tensor:
        chunk = math.ceil(n / self.world_size)
        pad = chunk - x.shape[0]
        if pad:
            x = torch.cat([x, x.new_zeros(pad, *x.shape[1:])])
        parts = [torch.empty_like(x) for _ in range(self.world_size)]
        self._collective(self.dist.all_gather, parts, x.contiguous())
        return torch.cat(parts)[:n]

    def any(self, flag: bool) -> bool:
        t = torch.tensor([1 if flag else 0], device=self.device)
        self._collective(self.dist.all_reduce, t, op=self.dist.ReduceOp.MAX)
        return bool(t.item())

    def barrier(self) -> None:
        self._collective(self.dist.barrier)


def launched_by_torchrun() -> bool:
    """True when the environment of torchrun (or another torch.distributed launcher) is set."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def from_environment(device: torch.device):
    """:class:`Sharded` under torchrun with more than one process (gloo on CPUs, NCCL on GPUs),
    else :data:`LOCAL`. Creates the default process group; :func:`shutdown` ends it."""
    if not launched_by_torchrun():
        return LOCAL
    import torch.distributed as dist
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend)
    return Sharded(device)


def root_cause(stderr: str) -> str:
    """The workers' error in the output of a failed torchrun launch: its last ``...Error: ...`` or
    ``...Exception...`` line that is not torchrun's own summary (``ChildFailedError``), else the
    last such line, else the last line."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if re.match(r"^(\[rank\d+\]:\s*)?[\w.]*(Error|Exception)\b", ln)]
    workers = [ln for ln in errors if "ChildFailedError" not in ln]
    return (workers or errors or lines or ["?"])[-1]


def is_worker_of_many() -> bool:
    """True in a process of a torchrun launch with more than one process."""
    return launched_by_torchrun()


def is_first_process() -> bool:
    """True in plain ``python`` and on rank 0 of a launch (the process that prints one-line errors)."""
    return int(os.environ.get("RANK", "0")) == 0


def shutdown(parallel) -> None:
    """End the process group of :func:`from_environment` (nothing for :data:`LOCAL`).

    Called from a ``finally``: on the normal path every rank first waits at a barrier, so that no
    rank tears the group down (closing its connections) while another still uses it, and all
    leave together; while an exception propagates (one rank may have failed alone), or once a
    collective failed (a process died; ``train.py`` then ends with its one line), it does not wait,
    which could hang, and only destroys this rank's side.
    """
    import sys
    if isinstance(parallel, Sharded) and parallel.dist.is_initialized():
        if sys.exc_info()[0] is None and not parallel.broken:
            parallel.barrier()
        parallel.dist.destroy_process_group()
