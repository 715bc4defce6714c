"""What else the host did during a run: steal time (the hypervisor's) and CPU spent by processes the benchmark
did not start, from /proc/stat, so a run on a starved or busy host is flagged rather than reported."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

STEAL_LIMIT = 0.05  # of the host's CPU time: above it, the run's numbers say more about the host than the code
FOREIGN_LIMIT_CORES = 0.15  # other processes' CPU: a training run or a build beside the benchmark


@dataclass(frozen=True)
class HostSample:
    busy_s: float  # CPU seconds of every core, idle and iowait excluded, steal excluded
    steal_s: float
    total_s: float

    @classmethod
    def now(cls) -> HostSample:
        """The aggregate `cpu` line of /proc/stat, in seconds."""
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        user, nice, system, idle, iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
        tick = os.sysconf("SC_CLK_TCK")
        return cls((user + nice + system + irq + softirq) / tick, steal / tick, sum(fields[:8]) / tick)


def host_report(start: HostSample, end: HostSample, own_cpu_s: float, duration_s: float) -> dict:
    """Steal as a fraction of the host's time, and the cores that processes other than the benchmark's (whose
    CPU seconds are `own_cpu_s`) kept busy; `quiet` is False where either is over its limit."""
    total = max(end.total_s - start.total_s, 1e-9)
    steal = (end.steal_s - start.steal_s) / total
    foreign = max(0.0, (end.busy_s - start.busy_s) - own_cpu_s) / duration_s
    return {"steal_fraction": round(steal, 4), "foreign_cores": round(foreign, 3),
            "quiet": steal <= STEAL_LIMIT and foreign <= FOREIGN_LIMIT_CORES}
