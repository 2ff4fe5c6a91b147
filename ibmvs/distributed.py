"""Several processes through ``torch.distributed``: one rank per device, launched by ``torchrun``.

``torchrun`` starts one process per rank and tells it who it is through environment variables
(``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``LOCAL_WORLD_SIZE``, ``MASTER_ADDR``,
``MASTER_PORT``). :func:`init_from_env` reads them, picks the rank's device (``cuda:LOCAL_RANK``
on a GPU machine, else the CPU) and the backend (NCCL on GPUs, gloo on CPUs) and joins the
process group. Without these variables it returns a single-process context whose collectives
are no-ops, so that the same code runs with and without ``torchrun``.

Failures. A rank that raises must not leave the others waiting at a collective forever. Work
that can fail runs inside :meth:`DistContext.guard`: every rank enters the guard for the same
step (e.g. one round of per-view depth maps), and at its end the ranks exchange their outcome
(one ``all_gather_object`` of a short message or ``None``). If any rank failed, every rank
raises :class:`RankFailedError` with the same one-line message naming the failed rank and what
it was doing (e.g. ``rank 1 failed on view 0003.png: RuntimeError: CUDA out of memory...``).
The failed rank also writes its traceback to a record file. A rank that dies without raising
(killed, segfault) is reported by ``torchrun``, which then stops the others.

Waiting. The synchronisation points of ibmvs (:meth:`DistContext.guard`, ``gather``, ``any``,
``barrier``) use a gloo group on the CPU (a second group beside NCCL on GPUs) whose timeout,
``IBMVS_DIST_TIMEOUT`` seconds (default :data:`DEFAULT_TIMEOUT_S`, 2 hours), bounds how long
ranks wait for each other, e.g. while rank 0 alone prepares the workspace of a large scene, or
for a rank that hangs. Tensor collectives (DDP, :meth:`DistContext.mean`) use the default group
with PyTorch's timeout.

See docs/DISTRIBUTED.md for how to launch runs on one or several machines.
"""
from __future__ import annotations

import contextlib
import datetime
import os
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence, TypeVar

import torch
import torch.distributed as dist

from ibmvs.errors import IbmvsError, InputError
from ibmvs.io.atomic import atomic_write_text

T = TypeVar("T")

#: Environment variables that ``torchrun`` sets for every worker and that :func:`init_from_env` needs.
REQUIRED_ENV = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")
#: Every variable ``torchrun`` sets for its workers: a process that launches ranks itself (a test,
#: a benchmark) removes them from the children's environment, so no rank inherits its own.
TORCHRUN_ENV = REQUIRED_ENV + ("LOCAL_RANK", "LOCAL_WORLD_SIZE", "GROUP_RANK", "ROLE_RANK", "TORCHELASTIC_RUN_ID")
#: Seconds the ranks may wait for each other at a synchronisation point before the run fails.
TIMEOUT_ENV = "IBMVS_DIST_TIMEOUT"
DEFAULT_TIMEOUT_S = 7200.0
#: Fault injection for tests of the failure handling: the item (view name) of this name raises.
FAIL_ENV = "IBMVS_FAIL_VIEW"


class RankFailedError(IbmvsError):
    """A rank failed in a guarded step; raised on every rank with the same message.

    Attributes:
        failures: ``[(rank, what, message)]`` of every rank that failed in the step.
        quiet: True on the ranks that should not print the message (it is printed by rank 0 and
            by the failed rank itself), so that a run of N ranks does not print it N times.
    """

    def __init__(self, message: str, failures: list[tuple[int, str, str]], quiet: bool = False):
        super().__init__(message)
        self.failures = failures
        self.quiet = quiet


@dataclass(frozen=True)
class DistContext:
    """Who this process is in the run.

    Attributes:
        rank: global rank in ``[0, world_size)``.
        world_size: number of ranks (1 without ``torchrun``).
        local_rank: rank on this machine (selects the GPU).
        device: this rank's device (``cuda:LOCAL_RANK`` or ``cpu``).
        backend: ``"nccl"`` or ``"gloo"`` when a process group is joined, ``None`` for a single
            process without one (every collective is then a no-op).
        group: the gloo group of the synchronisation points (``None``: the default group).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None
    group: object = field(default=None, repr=False, compare=False)

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes shared files and logs."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """True when a process group is joined (also with a single rank under ``torchrun``)."""
        return self.backend is not None

    # ------------------------------------------------------------------ collectives
    def barrier(self) -> None:
        """Wait until every rank is here (no-op for a single process)."""
        if self.distributed:
            dist.barrier(group=self.group)

    def shard(self, items: Sequence[T]) -> list[T]:
        """This rank's share of ``items`` (see :func:`shard`)."""
        return shard(items, self.rank, self.world_size)

    def gather(self, obj) -> list:
        """Every rank's ``obj`` (picklable), in rank order; ``[obj]`` for a single process."""
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size
        dist.all_gather_object(out, obj, group=self.group)
        return out

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """The element-wise mean of ``values`` over the ranks (a new tensor; same shape and device).

        On the default group (NCCL on GPUs): for steps that every rank reaches together."""
        if not self.distributed or self.world_size == 1:
            return values.clone()
        out = values.detach().to(self.device, torch.float64 if self.device.type == "cpu" else torch.float32).clone()
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return (out / self.world_size).to(values.device, values.dtype)

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is true on at least one."""
        if not self.distributed or self.world_size == 1:
            return bool(flag)
        t = torch.tensor([1 if flag else 0], dtype=torch.int32)
        dist.all_reduce(t, op=dist.ReduceOp.MAX, group=self.group)
        return bool(t.item())

    @contextlib.contextmanager
    def guard(self, what: str, record: Path | None = None, hint: str = "") -> Iterator[None]:
        """Run a step that may fail on every rank, then agree on its outcome.

        Every rank must enter the guard the same number of times (one collective at its end).
        Without a process group (no ``torchrun``) exceptions pass through unchanged.

        Args:
            what: what this rank does in the step, for the message (e.g. ``"view 0003.png"``).
            record: file where a failing rank writes its traceback (folder created).
            hint: appended to the message (e.g. how to continue).

        Raises:
            RankFailedError: on every rank when at least one rank raised in the block.
        """
        if not self.distributed:
            yield
            return
        error: BaseException | None = None
        mine = None
        try:
            yield
        except Exception as exc:  # noqa: BLE001 - every failure must reach the other ranks
            error = exc
            mine = (what, _one_line(exc), None)
            if record is not None and not isinstance(exc, IbmvsError):
                try:
                    record.parent.mkdir(parents=True, exist_ok=True)
                    atomic_write_text(record, f"rank {self.rank} of {self.world_size} failed on {what}\n\n"
                                              + traceback.format_exc())
                    mine = (what, mine[1], str(record))
                except OSError:
                    pass
        outcomes = self.gather(mine)
        failures = [(r, o[0], o[1] + (f" (traceback: {o[2]})" if o[2] else "")) for r, o in enumerate(outcomes)
                    if o is not None]
        if not failures:
            return
        everywhere = len(failures) == self.world_size and len({(w, m) for _, w, m in failures}) == 1
        if everywhere and (self.world_size > 1 or isinstance(error, IbmvsError)):
            message = failures[0][2]  # the same error everywhere (e.g. bad input): say it once
        else:
            message = "; ".join(f"rank {r} failed on {w}: {m}" for r, w, m in failures[:3])
            if len(failures) > 3:
                message += f"; {len(failures) - 3} more rank(s) failed"
        if hint:
            message += f"; {hint}"
        main_failed = failures[0][0] == 0
        quiet = not (self.is_main or (error is not None and not main_failed))
        raise RankFailedError(message, failures, quiet) from error


def shard(items: Sequence[T], rank: int, world_size: int) -> list[T]:
    """The share of ``items`` of ``rank``: a contiguous block, the blocks in rank order.

    Deterministic, disjoint over the ranks, and the ranks' blocks concatenated in rank order
    are ``items``; the blocks differ in length by at most one (the first ``len % world_size``
    ranks get one more). Contiguous rather than round-robin because neighbouring views tend to
    share source views, whose features a rank then computes once (its feature cache).
    """
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"shard: rank {rank} is not in [0, {world_size})")
    items = list(items)
    base, extra = divmod(len(items), world_size)
    start = rank * base + min(rank, extra)
    return items[start:start + base + (1 if rank < extra else 0)]


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    first = text[0] if text else ""
    if len(first) > 300:
        first = first[:297] + "..."
    return first if isinstance(exc, IbmvsError) else f"{type(exc).__name__}: {first}"


def _rank_device(name: str, local_rank: int, local_world: int) -> torch.device:
    """The device of a rank for ``--device name`` (``auto`` / ``cuda``: ``cuda:LOCAL_RANK``)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise InputError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N") from None
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise InputError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise InputError(f"--device {name}: CUDA is not available on this machine (use --device cpu)")
    if dev.index is not None and local_world > 1:
        raise InputError(f"--device {name}: with {local_world} ranks on this machine each rank uses "
                         f"cuda:LOCAL_RANK; pass --device cuda (or auto)")
    index = dev.index if dev.index is not None else local_rank
    if index >= torch.cuda.device_count():
        raise InputError(f"--device {name}: rank needs cuda:{index} but this machine has "
                         f"{torch.cuda.device_count()} CUDA device(s); start at most that many ranks per machine")
    return torch.device("cuda", index)


def _single_device(name: str) -> torch.device:
    """Best guess of a single process's device (the caller's own ``--device`` check reports errors)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(name)
    except RuntimeError:
        return torch.device("cpu")


def _int_env(name: str, default: int | None = None) -> int:
    value = os.environ.get(name)
    if value is None:
        if default is None:
            raise InputError(f"torch.distributed: {name} is not set (launch with torchrun)")
        return default
    try:
        return int(value)
    except ValueError:
        raise InputError(f"torch.distributed: {name}={value!r} is not an integer") from None


def _timeout() -> datetime.timedelta:
    value = os.environ.get(TIMEOUT_ENV)
    if not value:
        return datetime.timedelta(seconds=DEFAULT_TIMEOUT_S)
    try:
        seconds = float(value)
    except ValueError:
        raise InputError(f"{TIMEOUT_ENV}={value!r}: expected a number of seconds") from None
    if not seconds > 0:
        raise InputError(f"{TIMEOUT_ENV}={value!r}: must be > 0 seconds")
    return datetime.timedelta(seconds=seconds)


def init_from_env(device: str = "auto") -> DistContext:
    """Join the process group that ``torchrun`` describes, or return a single-process context.

    Idempotent: when the default process group already exists it is used as it is (every rank
    must then call this function at the same point: it may create the gloo group of the
    synchronisation points, a collective call).

    Args:
        device: the ``--device`` option: ``auto`` (``cuda:LOCAL_RANK`` when CUDA is available,
            else the CPU), ``cpu``, ``cuda`` (``cuda:LOCAL_RANK``) or ``cuda:N`` (only with one
            rank per machine).

    Returns:
        The context; NCCL for CUDA devices, gloo for the CPU.

    Raises:
        InputError: some of torchrun's variables are missing or the device does not exist.
    """
    launched = "RANK" in os.environ or "WORLD_SIZE" in os.environ
    if not dist.is_available() or (not launched and not dist.is_initialized()):
        if launched:
            raise InputError("torch.distributed: this PyTorch build has no distributed support")
        return DistContext(device=_single_device(device))
    local_rank = _int_env("LOCAL_RANK", 0)
    local_world = _int_env("LOCAL_WORLD_SIZE", 1 if not dist.is_initialized() else dist.get_world_size())
    dev = _rank_device(device, local_rank, local_world)
    if dist.is_initialized():
        return DistContext(dist.get_rank(), dist.get_world_size(), local_rank, dev, dist.get_backend(), _sync_group())
    missing = [k for k in REQUIRED_ENV if k not in os.environ]
    if missing:
        raise InputError(f"torch.distributed: {', '.join(missing)} not set (launch with torchrun)")
    rank, world_size = _int_env("RANK"), _int_env("WORLD_SIZE")
    if world_size < 1 or not 0 <= rank < world_size:
        raise InputError(f"torch.distributed: RANK={rank} is not in [0, WORLD_SIZE={world_size})")
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    timeout = _timeout()
    if backend == "nccl":  # PyTorch's timeout for the tensor collectives; a gloo group for the waits
        dist.init_process_group(backend, init_method="env://", rank=rank, world_size=world_size, device_id=dev)
    else:
        dist.init_process_group(backend, init_method="env://", rank=rank, world_size=world_size, timeout=timeout)
    return DistContext(rank, world_size, local_rank, dev, backend, _sync_group())


_SYNC_GROUP: list = []  # [the gloo group of the synchronisation points] once made


def _sync_group():
    """The gloo group of the synchronisation points: the default group when it is gloo, else a new one."""
    if not _SYNC_GROUP:
        if dist.get_backend() == "gloo":
            _SYNC_GROUP.append(None)
        else:
            _SYNC_GROUP.append(dist.new_group(backend="gloo", timeout=_timeout()))
    return _SYNC_GROUP[0]


def shutdown() -> None:
    """Leave the default process group (if any) and the groups made with it."""
    _SYNC_GROUP.clear()
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


@contextlib.contextmanager
def session(device: str = "auto") -> Iterator[DistContext]:
    """:func:`init_from_env`, and :func:`shutdown` at the end if this call joined the group."""
    joined = dist.is_available() and not dist.is_initialized()
    ctx = init_from_env(device)
    try:
        yield ctx
    finally:
        if joined and ctx.distributed:
            shutdown()


def inject_fault(name: str) -> None:
    """Raise when ``IBMVS_FAIL_VIEW`` names ``name`` (tests of the failure handling)."""
    if os.environ.get(FAIL_ENV) == name:
        raise RuntimeError(f"injected failure ({FAIL_ENV}={name})")


__all__ = [
    "DistContext", "RankFailedError", "init_from_env", "shard", "shutdown", "session", "inject_fault",
    "FAIL_ENV", "TIMEOUT_ENV", "DEFAULT_TIMEOUT_S",
]
