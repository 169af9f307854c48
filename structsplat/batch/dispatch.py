"""How ``batch --ray`` sizes its worker pool and hands inputs to workers; no Ray in here.

:func:`plan_workers` turns the cluster's nodes into a number of worker actors and the resources of
each: one per GPU where the cluster has GPUs, else one per ``cpus_per_worker`` cores of each node.
:class:`Dispatcher` is the bookkeeping of the driver's loop: which input goes to which idle worker
next, and what happens when a worker dies under an input (the input goes back to the front of the
queue, to be run by a worker on another node while one is alive there, up to ``retries`` times).
Both are plain Python so their rules are tested without a cluster.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from structsplat.errors import StructsplatError

__all__ = ["DEFAULT_CPUS_PER_WORKER", "Dispatcher", "WorkerPlan", "plan_workers"]

#: Cores per CPU worker when ``--ray-cpus-per-worker`` is not given (fewer on nodes that have fewer).
DEFAULT_CPUS_PER_WORKER = 4


@dataclass(frozen=True)
class WorkerPlan:
    """The worker actors to start.

    Args:
        count: number of actors
        num_cpus: CPU cores each one reserves (its torch threads)
        num_gpus: GPUs each one reserves (1 on a GPU cluster, else 0)
        capacity: how many such actors the cluster's nodes hold now
    """

    count: int
    num_cpus: int
    num_gpus: int
    capacity: int


def plan_workers(nodes: Sequence[Mapping[str, float]], *, todo: int, cpus_per_worker: int | None = None,
                 workers: int | None = None) -> WorkerPlan:
    """Size the worker pool from the alive nodes' resources.

    Args:
        nodes: each alive node's total resources (Ray's ``{"CPU": 8.0, "GPU": 1.0, ...}``) [nodes]
        todo: inputs still to do (no more actors than that)
        cpus_per_worker: cores per actor (None: 1 next to a GPU, else :data:`DEFAULT_CPUS_PER_WORKER`
            or the largest node's count where that is less)
        workers: number of actors (None: as many as the nodes hold); more than fit wait for resources

    Raises:
        StructsplatError: no node has a CPU, or none has ``cpus_per_worker`` of them.
    """
    cpus = [int(n.get("CPU", 0)) for n in nodes]
    gpus = [int(n.get("GPU", 0)) for n in nodes]
    largest = max(cpus, default=0)
    if largest < 1:
        raise StructsplatError("the Ray cluster has no node with a CPU to run a worker on")
    if any(gpus):
        per = cpus_per_worker or 1
        capacity = sum(min(g, c // per) for g, c in zip(gpus, cpus, strict=True))
        num_gpus = 1
    else:
        per = cpus_per_worker or min(DEFAULT_CPUS_PER_WORKER, largest)
        capacity = sum(c // per for c in cpus)
        num_gpus = 0
    if per > largest:
        raise StructsplatError(f"--ray-cpus-per-worker {per}: no node of the Ray cluster has {per} CPUs "
                               f"(the largest has {largest})")
    count = workers if workers is not None else capacity
    return WorkerPlan(count=max(1, min(count, todo)), num_cpus=per, num_gpus=num_gpus, capacity=capacity)


@dataclass
class _Worker:
    node: str | None = None  # None until the actor is ready
    busy: str | None = None  # the input it runs
    alive: bool = True


@dataclass
class Dispatcher:
    """The queue of inputs and the state of the workers.

    Workers are keys the caller chooses (ints); inputs are their output names. Call
    :meth:`add_worker` for each actor started, :meth:`ready` when it answered with its node,
    :meth:`assign` to get its next input, then :meth:`finished` or :meth:`died`.

    Args:
        names: the inputs to run, in order [inputs]
        retries: how many times an input whose worker died is run again
    """

    names: Sequence[str]
    retries: int = 2
    pending: deque[str] = field(init=False)
    attempts: dict[str, int] = field(init=False)
    failed_nodes: dict[str, set[str]] = field(init=False)
    workers: dict[int, _Worker] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.pending = deque(self.names)
        self.attempts = {n: 0 for n in self.names}
        self.failed_nodes = {n: set() for n in self.names}

    def add_worker(self, key: int) -> None:
        """A worker actor was started (not ready yet)."""
        self.workers[key] = _Worker()

    def ready(self, key: int, node: str) -> None:
        """The worker answered; it runs on ``node``."""
        self.workers[key].node = node

    def _allowed(self, name: str, node: str) -> bool:
        """Whether ``name`` may run on ``node``: not where its worker died, while a ready worker is
        alive on another node (it waits for that one); anywhere when none is."""
        bad = self.failed_nodes[name]
        if node not in bad:
            return True
        return not any(w.alive and w.node is not None and w.node not in bad for w in self.workers.values())

    def assign(self, key: int) -> str | None:
        """The next input for the idle, ready worker ``key``, or None (nothing it may run now)."""
        w = self.workers[key]
        if not w.alive or w.busy is not None or w.node is None:
            return None
        for name in self.pending:
            if self._allowed(name, w.node):
                self.pending.remove(name)
                self.attempts[name] += 1
                w.busy = name
                return name
        return None

    def idle(self) -> list[int]:
        """Ready, alive workers that run nothing, in the order they were added."""
        return [k for k, w in self.workers.items() if w.alive and w.busy is None and w.node is not None]

    def finished(self, key: int) -> str:
        """The worker finished its input (done or failed: not run again); returns the input."""
        w = self.workers[key]
        name, w.busy = w.busy, None
        assert name is not None, f"worker {key} had no input"
        return name

    def died(self, key: int) -> tuple[str | None, bool]:
        """The worker died. Returns (the input it ran or None, whether that input is queued again);
        a queued input goes first, and not to a worker on this node while another node has one."""
        w = self.workers[key]
        w.alive = False
        name, w.busy = w.busy, None
        if name is None:
            return None, False
        if w.node is not None:
            self.failed_nodes[name].add(w.node)
        if self.attempts[name] <= self.retries:
            self.pending.appendleft(name)
            return name, True
        return name, False

    def busy(self) -> int:
        """Number of inputs running now."""
        return sum(1 for w in self.workers.values() if w.busy is not None)

    def alive(self) -> int:
        """Number of worker actors alive (ready or starting)."""
        return sum(1 for w in self.workers.values() if w.alive)

    @property
    def done(self) -> bool:
        """Nothing is queued and nothing runs."""
        return not self.pending and self.busy() == 0
