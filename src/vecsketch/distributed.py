"""Process-group plumbing for data-parallel training over ``torch.distributed``.

vecsketch never starts processes: the user (or ``torchrun``) does, initialises
``torch.distributed`` (best with :func:`init_process_group` here, a drop-in for torch's), and
the training functions take a ``process_group`` argument:

- ``"auto"`` (their default): the default group when ``torch.distributed`` is initialised with
  more than one process, else None;
- ``None``: this process alone (no collective is ever called);
- ``"default"``: the default group (``torch.distributed.group.WORLD``);
- a ``torch.distributed.ProcessGroup``: that group (ranks are the group's ranks).

Every helper here takes such a value and does nothing (or the one-process answer) for None.
Collectives run on the tensors' device, so the group's backend must handle it: gloo for CPU
tensors, NCCL for CUDA tensors (one process per GPU).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch

from vecsketch._checks import describe

__all__ = [
    "init_process_group",
    "resolve_process_group",
    "rank_world",
    "is_main_process",
    "all_reduce_gradients",
    "all_reduce_sum",
    "broadcast_tensors",
    "broadcast_module",
    "all_gather_int64",
]

_SPEC = "'auto', 'default', None or a torch.distributed.ProcessGroup"


def _dist():
    import torch.distributed as dist

    return dist


def _initialised() -> bool:
    dist = _dist()
    return dist.is_available() and dist.is_initialized()


def init_process_group(*args: Any, **kwargs: Any) -> None:
    """``torch.distributed.init_process_group(*args, **kwargs)``, after loading the parts of
    torch that would otherwise keep the default group alive until the interpreter exits.

    Same arguments, same effect; use it in place of torch's. Why: the first optimiser a
    process builds imports ``torch._dynamo``, which imports ``torch.distributed.nn.functional``,
    whose functions take ``group=group.WORLD`` as a default argument, evaluated at import. When
    that import comes after the group exists, the group is kept by those defaults, and
    ``torch.distributed.destroy_process_group()`` cannot free it: its gloo threads then live on
    into the interpreter's shutdown, where a thread that still releases a tensor aborts the
    process (``terminate called without an active exception``, exit code -6, a few runs in a
    hundred with torch 2.13). Imported first, the defaults are None and the group is freed, its
    threads joined, when it is destroyed.

    Example::

        from vecsketch.distributed import init_process_group
        init_process_group("gloo", init_method="env://")   # under torchrun
        ...
        torch.distributed.destroy_process_group()
    """
    try:
        import torch._dynamo  # noqa: F401
    except Exception:  # pragma: no cover - a build without dynamo: nothing to load or capture
        pass
    _dist().init_process_group(*args, **kwargs)


def resolve_process_group(process_group: Any = "auto") -> Any:
    """The process group that ``process_group`` names, or None for one process.

    Returns:
        None (one process) or a ``torch.distributed.ProcessGroup``.

    Raises:
        ValueError: an unknown string, or a group asked for while ``torch.distributed`` is not
            initialised.
        TypeError: anything else than a string, None or a ProcessGroup.
    """
    if process_group is None:
        return None
    if isinstance(process_group, str):
        if process_group == "auto":
            if _initialised() and _dist().get_world_size() > 1:
                return _dist().group.WORLD
            return None
        if process_group != "default":
            raise ValueError(f"process_group must be {_SPEC}, got {process_group!r}")
        if not _initialised():
            raise ValueError(
                "process_group='default' needs torch.distributed.init_process_group first "
                "(or pass process_group=None for one process)"
            )
        return _dist().group.WORLD
    dist = _dist()
    if not dist.is_available() or not isinstance(process_group, dist.ProcessGroup):
        raise TypeError(f"process_group must be {_SPEC}, got {describe(process_group)}")
    if not dist.is_initialized():
        raise ValueError("process_group was given but torch.distributed is not initialised")
    return process_group


def rank_world(process_group: Any = "auto") -> tuple[int, int]:
    """(this process's rank in the group, the group's size); (0, 1) for None."""
    group = resolve_process_group(process_group)
    if group is None:
        return 0, 1
    dist = _dist()
    rank = dist.get_rank(group)
    if rank < 0:
        raise ValueError(
            f"this process (global rank {dist.get_rank()}) is not a member of process_group"
        )
    return rank, dist.get_world_size(group)


def is_main_process(process_group: Any = "auto") -> bool:
    """True on the group's rank 0 (the one that writes files and shows progress)."""
    return rank_world(process_group)[0] == 0


def _flat_per_dtype(
    tensors: Sequence[torch.Tensor],
    collective: Callable[[torch.Tensor], object],
    *,
    bools_as_uint8: bool = False,
) -> None:
    """Run ``collective(flat)`` (in place) once per dtype on the tensors of that dtype
    concatenated flat, then copy the result back into each tensor (in place, no autograd).

    One collective per dtype instead of one per tensor: the latency of a collective, not its
    size, dominates for the many small tensors of a step. ``bools_as_uint8``: bool tensors
    travel as uint8 (backends such as NCCL have no bool type).
    """
    by_dtype: dict[torch.dtype, list[torch.Tensor]] = {}
    for t in tensors:
        by_dtype.setdefault(t.dtype, []).append(t)
    for dtype, same in by_dtype.items():
        wire = torch.uint8 if bools_as_uint8 and dtype == torch.bool else dtype
        flat = torch.cat([t.detach().reshape(-1).to(wire) for t in same])
        collective(flat)
        offset = 0
        with torch.no_grad():
            for t in same:
                n = t.numel()
                t.copy_(flat[offset : offset + n].view(t.shape).to(dtype))
                offset += n


def all_reduce_sum(tensors: Sequence[torch.Tensor], process_group: Any = "auto") -> None:
    """Sum each tensor over the group's processes, in place (every process gets the sums).

    The tensors travel flattened: one collective per dtype, whatever their number. Every
    process must pass tensors of the same shapes in the same order.
    """
    group = resolve_process_group(process_group)
    if group is None or not tensors:
        return
    dist = _dist()
    _flat_per_dtype(tensors, lambda flat: dist.all_reduce(flat, op=dist.ReduceOp.SUM, group=group))


def all_reduce_gradients(
    params: Sequence[torch.Tensor],
    process_group: Any = "auto",
    *,
    extra: Sequence[torch.Tensor] = (),
) -> None:
    """Sum every parameter's ``.grad`` over the group's processes (in place).

    A parameter without a gradient on some process takes part with zeros, so every process
    ends with the same gradient; one that has no gradient on any process keeps ``grad=None``
    (an optimiser then skips it, as it would in one process). ``extra`` tensors (e.g. the
    step's loss values) are summed in the same collective.
    """
    group = resolve_process_group(process_group)
    if group is None:
        return
    params = list(params)
    if not params:
        all_reduce_sum(extra, group)
        return
    # Counts of processes that had a gradient, in the gradients' dtype: one collective.
    ref = params[0]
    had = torch.tensor([p.grad is not None for p in params], dtype=ref.dtype, device=ref.device)
    grads = []
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        grads.append(p.grad)
    all_reduce_sum(grads + list(extra) + [had], group)
    for p, n in zip(params, had.tolist(), strict=True):
        if n == 0:
            p.grad = None


def broadcast_tensors(
    tensors: Sequence[torch.Tensor], process_group: Any = "auto", *, src: int = 0
) -> None:
    """Overwrite each tensor, in place, with its value on the group's rank ``src``.

    One collective per dtype (bool tensors travel as uint8). Every process must pass tensors
    of the same shapes in the same order.
    """
    group = resolve_process_group(process_group)
    if group is None or not tensors:
        return
    dist = _dist()
    _flat_per_dtype(tensors, lambda flat: dist.broadcast(flat, group=group, group_src=src),
                    bools_as_uint8=True)  # fmt: skip


def broadcast_module(module: torch.nn.Module, process_group: Any = "auto", *, src: int = 0) -> None:
    """Give every process rank ``src``'s parameters and buffers of ``module`` (in place)."""
    broadcast_tensors(
        [p.data for p in module.parameters()] + [b.data for b in module.buffers()],
        process_group,
        src=src,
    )


def all_gather_int64(
    values: Sequence[int], process_group: Any = "auto", *, device: torch.device | str = "cpu"
) -> list[list[int]]:
    """Every process's ``values`` (the same count on each), in rank order.

    For cheap agreement checks (same clip, same settings, same checkpoint) before training:
    a mismatch can then be reported on every process instead of hanging in a collective.
    ``device`` must suit the group's backend (a CUDA device for NCCL).
    """
    group = resolve_process_group(process_group)
    mine = torch.tensor(list(values), dtype=torch.int64, device=device)
    if group is None:
        return [mine.tolist()]
    dist = _dist()
    out = [torch.empty_like(mine) for _ in range(dist.get_world_size(group))]
    dist.all_gather(out, mine, group=group)
    return [t.tolist() for t in out]
