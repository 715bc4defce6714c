"""Several worker processes on one port: the parent binds the socket, each worker loads the models once and
serves with its own micro-batcher; SIGTERM drains every worker (streams get 1001, requests finish), exit 0.

A worker that dies is started again; Prometheus metrics are shared through prometheus-client's multiprocess
mode, so /metrics on any worker reports every worker.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import signal
import socket
import tempfile
import threading
import time
from multiprocessing.process import BaseProcess
from pathlib import Path

from service.process.server import serve_on
from service.settings import Settings

log = logging.getLogger("service")
RESTART_PAUSE_S = 1.0
ORPHAN_CHECK_S = 0.5


def _worker(overrides: dict, sock: socket.socket, parent: int) -> None:
    """One worker process (spawned: nothing of the parent's onnxruntime state is inherited)."""
    threading.Thread(target=_stop_when_orphaned, args=(parent,), daemon=True).start()
    serve_on(Settings(**overrides), [sock])


def _stop_when_orphaned(parent: int) -> None:
    """A worker whose supervisor was killed outright drains and stops, instead of holding the port forever."""
    while os.getppid() == parent:
        time.sleep(ORPHAN_CHECK_S)
    os.kill(os.getpid(), signal.SIGTERM)


class Supervisor:
    def __init__(self, overrides: dict, workers: int, sock: socket.socket) -> None:
        self.overrides, self.workers, self.sock = overrides, workers, sock
        self.context = multiprocessing.get_context("spawn")
        self.processes: list[BaseProcess] = []
        self.stopping = False
        self.terminated: set[int | None] = set()  # the pids sent SIGTERM: one each (a second skips the drain)

    def _start_one(self) -> BaseProcess:
        process = self.context.Process(target=_worker, args=(self.overrides, self.sock, os.getpid()), daemon=False)
        process.start()
        return process

    def _stop(self, signum: int, frame) -> None:
        self.stopping = True
        self._terminate()

    def _terminate(self) -> None:
        for process in self.processes:
            if process.is_alive() and process.pid not in self.terminated:
                self.terminated.add(process.pid)
                process.terminate()  # SIGTERM on POSIX

    def _clean(self, process: BaseProcess) -> bool:
        """Stopped cleanly: drained (exit 0), or ended by the stop's SIGTERM before it served (nothing to drain:
        a serving worker handles SIGTERM itself)."""
        return process.exitcode == 0 or (process.exitcode == -signal.SIGTERM and process.pid in self.terminated)

    def run(self) -> int:
        """Runs until SIGTERM or SIGINT; the exit status is 0 when every worker stopped cleanly."""
        signal.signal(signal.SIGTERM, self._stop)
        signal.signal(signal.SIGINT, self._stop)
        self.processes = [self._start_one() for _ in range(self.workers)]
        log.info("workers started", extra={"workers": self.workers, "pids": [p.pid for p in self.processes]})
        while not self.stopping:
            for index, process in enumerate(self.processes):
                if not process.is_alive() and not self.stopping:
                    log.error("worker died; starting another", extra={"pid": process.pid,
                                                                     "exit_code": process.exitcode})
                    _mark_dead(process.pid)
                    time.sleep(RESTART_PAUSE_S)
                    if not self.stopping:  # a stop during the pause starts no one
                        self.processes[index] = self._start_one()
            time.sleep(0.2)
        self._terminate()  # a worker started while the stop came
        for process in self.processes:
            process.join()
        log.info("workers stopped", extra={"exit_codes": [process.exitcode for process in self.processes]})
        return 0 if all(self._clean(process) for process in self.processes) else 1


def _mark_dead(pid: int | None) -> None:
    if pid is not None and os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        from prometheus_client import multiprocess

        multiprocess.mark_process_dead(pid)


def metrics_folder() -> Path:
    """An empty folder for the workers' metric files, named in PROMETHEUS_MULTIPROC_DIR before any worker starts
    (a folder given there is emptied: values of an earlier run would otherwise be summed in)."""
    given = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    folder = Path(given) if given else Path(tempfile.mkdtemp(prefix="mgcn-metrics-"))
    if given:
        shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True, exist_ok=True)
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(folder)
    return folder
