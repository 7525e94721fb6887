"""Collectives for the quantizer and the masked BatchNorm, decided at call time: Lightning
builds the model before the process group exists, so nothing here is fixed at construction.
Without a process group (or with one process) every function is the identity."""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import Tensor


def world_size() -> int:
    """Processes in the default group now (1 when there is none)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return 1


def rank() -> int:
    """This process's rank in the default group (0 when there is none)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return 0


def share_host_rng(device: torch.device) -> None:
    """Set torch's CPU generator on every rank to rank 0's (through `device`, the collectives'
    device), so that host-side draws agree on every rank from then on. Called once."""
    if world_size() > 1:
        state = torch.get_rng_state().to(device)
        dist.broadcast(state, src=0)
        torch.set_rng_state(state.cpu())


def all_reduce_sum_(*tensors: Tensor) -> None:
    """Sum each tensor over all ranks, in place."""
    if world_size() > 1:
        for t in tensors:
            dist.all_reduce(t, op=dist.ReduceOp.SUM)


def all_gather_stack(x: Tensor) -> Tensor:
    """x of the same shape on each rank -> (world_size, *x.shape), rows in rank order, the same
    on every rank ((1, *x.shape) without a process group)."""
    size = world_size()
    if size == 1:
        return x.unsqueeze(0)
    parts = [torch.empty_like(x) for _ in range(size)]
    dist.all_gather(parts, x.contiguous())
    return torch.stack(parts)


def broadcast_(tensor: Tensor, src: int = 0) -> Tensor:
    """Every rank gets rank `src`'s values, in place."""
    if world_size() > 1:
        dist.broadcast(tensor, src=src)
    return tensor


def all_gather_rows(x: Tensor) -> Tensor:
    """(M_r, d) on each rank -> (sum of M_r, d) on every rank, rows in rank order (M_r may differ)."""
    size = world_size()
    if size == 1:
        return x
    count = torch.tensor([x.shape[0]], device=x.device)
    counts = [torch.zeros_like(count) for _ in range(size)]
    dist.all_gather(counts, count)
    counts = [int(c) for c in counts]
    padded = x.new_zeros((max(counts), *x.shape[1:]))
    padded[: x.shape[0]] = x
    parts = [torch.empty_like(padded) for _ in range(size)]
    dist.all_gather(parts, padded)
    return torch.cat([p[:c] for p, c in zip(parts, counts, strict=True)])


class AgreedLater:
    """A host flag OR-ed over the ranks, to be read one step later without waiting for the work
    queued since: the all-reduce on the device and the copy of its result to host memory are
    queued now, and `read()` waits for those alone (on a GPU, an event recorded after the copy;
    a `.item()` of the device tensor would wait for everything queued after it too). Every rank
    reads the same value, so every rank takes the same decision at the same step."""

    def __init__(self, value: bool, device: torch.device) -> None:
        flag = torch.full((1,), float(value), device=device)
        if world_size() > 1:
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        cuda = flag.device.type == "cuda"
        self._host = torch.empty(1, pin_memory=cuda)
        self._host.copy_(flag, non_blocking=cuda)
        self._done = None
        if cuda:
            self._done = torch.cuda.Event()
            self._done.record()

    def read(self) -> bool:
        if self._done is not None:
            self._done.synchronize()
        return bool(self._host[0] > 0)  # host memory: no device read
