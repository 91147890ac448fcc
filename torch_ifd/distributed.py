"""Running torch_ifd on several processes or machines with :mod:`torch.distributed`.

``torchrun`` (``python -m torch.distributed.run``) starts ``N`` copies of a program and tells each
one who it is through environment variables (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``LOCAL_WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``). This module reads them, joins the
process group (gloo for CPU work; gloo for Python objects plus NCCL for CUDA tensors on GPUs),
splits a list of jobs so that every rank gets about the same amount of work, and exchanges the
small Python objects a job needs (a plan from rank 0, a summary back to it).

``torchrun --nproc-per-node N -m torch_ifd denoise FOLDER -o OUT`` is built on these helpers; the
filters themselves need nothing from here to train under ``DistributedDataParallel``
(see :doc:`/distributed`).

Importing this module does not import torch: the command line reads :func:`torchrun_world`
before it loads anything heavy.
"""
from __future__ import annotations

import datetime
import heapq
import os
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, List, Optional, Sequence

__all__ = [
    "World",
    "torchrun_world",
    "available_cores",
    "threads_per_rank",
    "backend_for",
    "split_by_cost",
    "process_group",
    "broadcast_object",
    "gather_objects",
]

#: how long a rank waits for the others at a collective (the plan, the final summary): a rank whose
#: share holds one huge image may finish hours after the others, which must not time out meanwhile
COLLECTIVE_TIMEOUT = datetime.timedelta(hours=24)


@dataclass(frozen=True)
class World:
    """Where this process sits among the processes ``torchrun`` started.

    Attributes
    ----------
    rank : int
        Global rank, ``0 <= rank < size``.
    size : int
        Number of processes on all machines (``WORLD_SIZE``).
    local_rank : int
        Rank among the processes of this machine (``LOCAL_RANK``; picks the GPU).
    local_size : int
        Number of processes on this machine (``LOCAL_WORLD_SIZE``; divides its cores).
    """

    rank: int = 0
    size: int = 1
    local_rank: int = 0
    local_size: int = 1


def _env_int(env, name: str, default: Optional[int]) -> int:
    text = env.get(name)
    if text is None:
        if default is None:
            raise ValueError(f"environment variable {name} is missing (torchrun sets RANK, WORLD_SIZE, LOCAL_RANK)")
        return default
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"environment variable {name} must be an integer, got {text!r}") from None


def torchrun_world(environ=None) -> Optional[World]:
    """The :class:`World` described by torchrun's environment variables, or None outside torchrun.

    Parameters
    ----------
    environ : mapping, optional
        The environment to read (default ``os.environ``).

    Returns
    -------
    World or None
        None unless both ``WORLD_SIZE`` and ``RANK`` are set, so a plain run is unaffected.

    Raises
    ------
    ValueError
        A variable is not an integer, or the ranks are inconsistent.

    Examples
    --------
    >>> torchrun_world({})  # not started by torchrun
    >>> torchrun_world({"RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"})
    World(rank=1, size=2, local_rank=1, local_size=2)
    """
    env = os.environ if environ is None else environ
    if "WORLD_SIZE" not in env or "RANK" not in env:
        return None
    size = _env_int(env, "WORLD_SIZE", None)
    rank = _env_int(env, "RANK", None)
    local_rank = _env_int(env, "LOCAL_RANK", rank)
    local_size = _env_int(env, "LOCAL_WORLD_SIZE", size)
    if size < 1 or not 0 <= rank < size or not 0 <= local_rank < local_size <= size:
        raise ValueError(f"inconsistent torchrun environment: RANK={rank}, WORLD_SIZE={size}, "
                         f"LOCAL_RANK={local_rank}, LOCAL_WORLD_SIZE={local_size}")
    return World(rank, size, local_rank, local_size)


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, which containers and ``taskset`` narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS and Windows have no affinity masks
        return max(1, os.cpu_count() or 1)


def threads_per_rank(local_size: int, cores: Optional[int] = None) -> int:
    """Intra-op threads for each of ``local_size`` processes sharing ``cores`` cores (at least 1).

    ``torchrun`` sets ``OMP_NUM_THREADS=1`` for every worker when it starts several per machine,
    which leaves all but ``local_size`` cores idle; an even share uses them without the
    processes' thread pools competing for the same cores.

    Examples
    --------
    >>> threads_per_rank(2, cores=16), threads_per_rank(2, cores=2), threads_per_rank(4, cores=2)
    (8, 1, 1)
    """
    if isinstance(local_size, bool) or not isinstance(local_size, int) or local_size < 1:
        raise ValueError(f"local_size must be an integer >= 1, got {local_size!r}")
    cores = available_cores() if cores is None else cores
    return max(1, cores // local_size)


def backend_for(device) -> str:
    """The process-group backend for work on ``device``: ``"gloo"`` on CPU, ``"cpu:gloo,cuda:nccl"`` on CUDA.

    With the combined backend, tensors on the GPU go through NCCL and Python objects (plans and
    summaries, kept in CPU memory) through gloo.

    Examples
    --------
    >>> backend_for("cpu"), backend_for("cuda:0")
    ('gloo', 'cpu:gloo,cuda:nccl')
    """
    kind = str(device).split(":")[0] if device is not None else "cpu"
    return "cpu:gloo,cuda:nccl" if kind == "cuda" else "gloo"


def split_by_cost(costs: Sequence[float], parts: int) -> List[List[int]]:
    """Split jobs into ``parts`` lists of indices whose summed costs are as even as a greedy pass makes them.

    Longest-processing-time first: the jobs, largest first, each go to the part with the least
    work so far (ties: the lower part). The largest part is at most 4/3 of the optimum
    (Graham 1969). Each part keeps its jobs in their original order. The result is a pure function of
    ``costs``, so every rank computes the same split.

    Parameters
    ----------
    costs : sequence of float
        Cost of each job (here: pixels in the image), ``>= 0``.
    parts : int
        Number of parts (ranks), ``>= 1``.

    Returns
    -------
    list of ``parts`` lists of int
        Part ``r`` holds the indices of the jobs of rank ``r``.

    References
    ----------
    R. L. Graham, "Bounds on multiprocessing timing anomalies", SIAM J. Appl. Math. 17(2), 1969.

    Examples
    --------
    >>> split_by_cost([100, 60, 40, 1], 2)  # loads 101 and 100
    [[0, 3], [1, 2]]
    """
    if isinstance(parts, bool) or not isinstance(parts, int) or parts < 1:
        raise ValueError(f"parts must be an integer >= 1, got {parts!r}")
    values = [float(c) for c in costs]
    if any(not (c >= 0) or c == float("inf") for c in values):
        raise ValueError(f"costs must be finite and >= 0, got {[c for c in values if not (0 <= c < float('inf'))][:3]}")
    heap = [(0.0, r) for r in range(parts)]
    owned: List[List[int]] = [[] for _ in range(parts)]
    for i in sorted(range(len(values)), key=lambda i: (-values[i], i)):
        load, r = heapq.heappop(heap)
        owned[r].append(i)
        heapq.heappush(heap, (load + values[i], r))
    return [sorted(o) for o in owned]


@contextmanager
def process_group(world: World, device=None) -> Iterator[None]:
    """Join the default process group for ``world`` (backend from :func:`backend_for`), and leave it at exit.

    ``device``: where this rank computes; for CUDA it becomes the current GPU (without an index:
    GPU ``local_rank``, modulo the GPUs present). Rendezvous comes from torchrun's ``MASTER_ADDR`` / ``MASTER_PORT`` (``init_method="env://"``).
    A group that is already initialised (the caller's own) is used as it is and left alone.
    """
    import torch.distributed as dist

    if dist.is_initialized():
        yield
        return
    backend = backend_for(device)
    if "cuda" in backend:
        import torch

        device = torch.device(device)
        index = device.index if device.index is not None else world.local_rank % max(1, torch.cuda.device_count())
        torch.cuda.set_device(index)  # NCCL binds each rank to the GPU that is current when it starts
    dist.init_process_group(backend=backend, init_method="env://", rank=world.rank, world_size=world.size,
                            timeout=COLLECTIVE_TIMEOUT)
    try:
        yield
    finally:
        dist.destroy_process_group()


def broadcast_object(obj, src: int = 0):
    """``obj`` of rank ``src``, on every rank (a picklable Python object; the others pass anything)."""
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def gather_objects(obj, dst: int = 0) -> Optional[list]:
    """Every rank's ``obj`` in rank order on rank ``dst`` (None on the other ranks)."""
    import torch.distributed as dist

    boxes = [None] * dist.get_world_size() if dist.get_rank() == dst else None
    dist.gather_object(obj, boxes, dst=dst)
    return boxes
