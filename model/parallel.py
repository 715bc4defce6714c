"""Data-parallel training over processes on one machine: each process computes the gradient of its share of
every batch, and one gloo all-reduce averages the gradients, so every process takes the same optimiser step
from the same weights.

Why processes and not threads: on the 2-core Xeon with AMX two one-thread processes trained 11-12% more
windows/s than one two-thread process (docs/experiments.md). Much of a `small` step runs on one thread
whatever torch's thread count: numpy's tanh and dropout masks, Python's dispatch of a few thousand small ops,
and ops too small to split.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from multiprocessing.connection import Connection
from typing import Any

import torch
from torch import distributed

# Collectives wait this long for a peer, e.g. while the leader validates; a dead peer fails them at once.
PEER_TIMEOUT = timedelta(hours=2)


@dataclass(frozen=True)
class Replica:
    """This process's place among `world` data-parallel processes; rank 0 leads (validates, logs, saves).
    With a world of 1 every collective is the identity, and nothing of torch.distributed is touched."""

    rank: int = 0
    world: int = 1

    @property
    def leader(self) -> bool:
        return self.rank == 0

    def share(self, batch: torch.Tensor) -> torch.Tensor:
        """This process's contiguous slice of a batch that every process built identically."""
        if len(batch) % self.world:
            raise ValueError(f"a batch of {len(batch)} does not split evenly over {self.world} processes")
        size = len(batch) // self.world
        return batch[self.rank * size:(self.rank + 1) * size]

    def average(self, parameters: list[torch.Tensor], loss: torch.Tensor) -> torch.Tensor:
        """Replaces each parameter's gradient, and the loss, by their mean over the processes (one all-reduce
        of one flat buffer); returns the mean loss. Equal shares make it the whole batch's gradient."""
        if self.world == 1:
            return loss.detach()
        gradients = [p.grad if p.grad is not None else torch.zeros_like(p) for p in parameters]
        flat = torch.cat([g.reshape(-1) for g in gradients] + [loss.detach().float().reshape(1)])
        distributed.all_reduce(flat)
        flat /= self.world
        for parameter, gradient, mean in zip(parameters, gradients, flat[:-1].split([g.numel() for g in gradients])):
            parameter.grad = mean.view_as(gradient).to(gradient.dtype)
        return flat[-1]

    def any(self, flag: bool) -> bool:
        """True on every process when it is true on one: a stop request reaches all at the same batch."""
        if self.world == 1:
            return flag
        vote = torch.tensor([float(flag)])
        distributed.all_reduce(vote, op=distributed.ReduceOp.MAX)
        return bool(vote.item())

    def gather(self, value: Any) -> list[Any]:
        """Every process's `value`, in rank order (each RNG state, for a checkpoint that resumes them all)."""
        if self.world == 1:
            return [value]
        values: list[Any] = [None] * self.world
        distributed.all_gather_object(values, value)
        return values

    def close(self) -> None:
        if self.world > 1 and distributed.is_initialized():
            distributed.destroy_process_group()


def resolve_processes(choice: str, threads: int, device_type: str) -> int:
    """`auto`: two data-parallel processes sharing the threads on a CPU given two or more, else one (a GPU, or
    one thread as in the paired long runs). Measured with bench/train_step.py; a number is taken as it is."""
    if choice != "auto":
        if not choice.isdigit() or int(choice) < 1:
            raise ValueError(f"processes must be 'auto' or a positive number, got {choice!r}")
        return int(choice)
    return 2 if device_type == "cpu" and threads >= 2 else 1


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def join(rank: int, world: int, port: int) -> Replica:
    """Joins the loopback process group of `world` processes (blocks until all have joined)."""
    distributed.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
                                   timeout=PEER_TIMEOUT)
    return Replica(rank, world)


def _follower(target: Callable[..., Any], rank: int, world: int, port: int, arguments: tuple,
              reports: Connection) -> None:
    # The leader owns the terminal and the signals: Ctrl-C or SIGTERM stop it after the current batch, and its
    # stop vote stops the followers at the same batch. A follower's error goes to the leader, which shows it
    # only where its own error does not already say it (a bad argument fails every process alike).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with open(os.devnull, "w") as quiet:
        os.dup2(quiet.fileno(), 1)
        try:
            replica = join(rank, world, port)
            try:
                target(*arguments, replica=replica)
            finally:
                replica.close()
        except BaseException as error:
            reports.send((type(error).__name__, f"data-parallel process {rank}: {traceback.format_exc()}"))
            sys.exit(1)


@dataclass
class Followers:
    """The spawned processes of a group and the ends of their error reports."""

    processes: list[multiprocessing.process.BaseProcess]
    reports: list[Connection]

    def join(self, timeout_s: float = 60) -> list[tuple[str, str]]:
        """Waits for them to exit; returns the errors they reported: (exception type, traceback)."""
        for process in self.processes:
            process.join(timeout=timeout_s)
        errors = []
        for report in self.reports:
            try:
                errors.append(report.recv())
            except EOFError:  # closed without a report: it finished cleanly
                pass
        return errors


def start_followers(target: Callable[..., Any], world: int, *arguments: Any) -> tuple[Replica, Followers]:
    """Spawns world - 1 followers running target(*arguments, replica=...) and joins their group as the leader."""
    port = _free_port()
    context = multiprocessing.get_context("spawn")
    processes, reports = [], []
    for rank in range(1, world):
        receiver, sender = context.Pipe(duplex=False)
        process = context.Process(target=_follower, args=(target, rank, world, port, arguments, sender), daemon=True)
        process.start()
        sender.close()  # the follower holds the only sending end: its exit ends the report
        processes.append(process)
        reports.append(receiver)
    return join(0, world, port), Followers(processes, reports)


def run_replicated(target: Callable[..., Any], world: int, *arguments: Any) -> Any:
    """Runs target(*arguments, replica=...) in this process as the leader and in world - 1 spawned followers;
    returns the leader's result. A follower that fails makes the leader's next collective fail: the leader then
    raises with the follower's error."""
    if world == 1:
        return target(*arguments, replica=Replica())
    replica, followers = start_followers(target, world, *arguments)
    error: BaseException | None = None
    try:
        result = target(*arguments, replica=replica)
    except BaseException as caught:
        error = caught
    replica.close()
    reports = followers.join()
    # the same kind of error in the leader (a bad argument fails every process alike) says it all; otherwise
    # (no error, or a collective broken by the follower's exit) the follower's report says why
    if any(error is None or kind != type(error).__name__ for kind, _ in reports):
        raise RuntimeError("\n".join(text for _, text in reports)) from error
    if error is not None:
        raise error
    return result
