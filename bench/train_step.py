"""Training throughput: windows/s of one full optimisation step per preset, over the settings that matter.

    python -m bench.train_step --presets small --rounds 5    # writes bench/results/train_step.json

Times the same step `mgcn-train` runs (model.training.make_train_step): forward, MPJPE loss,
backward, clip, Adam. Every setting gets warm-up steps (compilation included), then timed blocks;
settings are interleaved block by block so that a slow spell of a shared machine hits all of them.
Inputs are random windows of realistic scale: throughput does not depend on the data. Data-parallel
settings (`--processes`, model/parallel.py) run one follower process beside this one, which takes the same
steps on its share of each batch; their windows/s count the whole batch.
"""

from __future__ import annotations

import importlib.util
import itertools
import multiprocessing
import platform
import statistics
import subprocess
import tempfile
import time
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection
from pathlib import Path

import torch
from tqdm import tqdm

from bench.records import RESULTS, ROOT, command_line, write_json
from model import build_model
from model.parallel import Replica, start_followers
from model.training import Recipe, bf16_unit, make_optimizer, make_train_step

ONE_PROCESS = Replica()  # no data parallelism


@dataclass(frozen=True)
class Setting:
    preset: str
    precision: str
    compile: bool
    threads: int  # per process
    batch: int  # windows a step, over all processes
    processes: int = 1

    @property
    def label(self) -> str:
        return (f"{self.preset} {self.precision} {'compiled' if self.compile else 'eager'} "
                f"{self.processes}x{self.threads}t b{self.batch}")


def settings_for(preset: str, batches: list[int], default_batch: int, threads: list[int]) -> list[Setting]:
    """Every precision x compile x threads at the default batch, and every batch (eager) at each precision."""
    grid = {Setting(preset, p, c, t, default_batch)
            for p, c, t in itertools.product(("fp32", "bf16"), (False, True), threads)}
    grid |= {Setting(preset, p, False, max(threads), b) for p, b in itertools.product(("fp32", "bf16"), batches)}
    return sorted(grid, key=lambda s: (s.batch, s.threads, s.precision, s.compile))


def parallel_settings(preset: str, default_batch: int, threads: list[int], processes: list[int]) -> list[Setting]:
    """Each precision at the default batch, eager, over data-parallel processes sharing the most threads."""
    return [Setting(preset, p, False, max(1, max(threads) // n), default_batch, n)
            for n in processes if n > 1 for p in ("fp32", "bf16")]


def network_at(ref: str, preset: str, horizon: int) -> torch.nn.Module:
    """The network as model/mgcn.py defined it at git revision `ref`, to time an earlier pipeline in the same run."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{ref}:model/mgcn.py"], check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / f"mgcn_{ref}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    from model.presets import make_config

    return module.MGCN(make_config(preset, horizon=horizon))


class _Relay:
    """The leader's end of one data-parallel runner's link to the follower: tells it how many steps to run."""

    def __init__(self, connection: Connection, index: int) -> None:
        self.connection, self.index = connection, index

    def send(self, steps: int) -> None:
        self.connection.send((self.index, steps))


class Runner:
    """One setting's model, optimiser and step, ready to be timed.

    With `ref`, the network of that git revision trained as that revision did: float32, eager,
    plain MPJPE, the default (per-parameter) Adam and clip.
    """

    def __init__(self, setting: Setting, horizon: int, ref: str | None = None, replica: Replica = ONE_PROCESS,
                 follower: _Relay | None = None) -> None:
        torch.manual_seed(0)
        self.setting, self.ref, self.follower = setting, ref, follower
        if ref is None:
            self.model = build_model(setting.preset, horizon=horizon).train()
            optimizer = make_optimizer(self.model, 5e-4)
        else:
            self.model = network_at(ref, setting.preset, horizon).train()
            optimizer = torch.optim.Adam(self.model.parameters(), lr=5e-4)
        self.step = make_train_step(self.model, optimizer, Recipe(velocity_weight=0.0 if ref else 0.5),
                                    setting.precision, setting.compile,
                                    average_gradients=replica.average)
        frames = self.model.config.sequence_frames
        generator = torch.Generator().manual_seed(1)
        base = torch.randn(setting.batch, 1, 66, generator=generator) * 300
        windows = base + torch.randn(setting.batch, frames, 66, generator=generator).cumsum(1) * 5
        self.windows = replica.share(windows)

    def run(self, steps: int) -> float:
        """Seconds per step over `steps` steps (the follower, if any, takes the same steps at the same time)."""
        if self.follower is not None:
            self.follower.send(steps)
        torch.set_num_threads(self.setting.threads)
        started = time.perf_counter()
        for _ in range(steps):
            self.step(self.windows)
        return (time.perf_counter() - started) / steps


def _follow(settings: list[Setting], horizon: int, commands: Connection, replica: Replica) -> None:
    """A follower of the data-parallel settings: runs the steps the leader's runner of each asks for."""
    runners = [Runner(s, horizon, replica=replica) for s in settings]
    while (command := commands.recv()) is not None:
        index, steps = command
        runners[index].run(steps)


def main(argv: list[str] | None = None) -> None:
    parser = command_line("bench.train_step", __doc__)
    parser.add_argument("--presets", nargs="+", default=["small", "paper"])
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--batches", nargs="+", type=int, default=[64, 128, 256, 512])
    parser.add_argument("--default-batch", type=int, default=256)
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--processes", nargs="+", type=int, default=[1, 2],
                        help="data-parallel processes (above 1: sharing the most --threads, at the default batch)")
    parser.add_argument("--rounds", type=int, default=5, help="timed blocks per setting (median reported)")
    parser.add_argument("--block-seconds", type=float, default=2.0, help="about how long one timed block runs")
    parser.add_argument("--baseline-ref", default=None,
                        help="also time the network and step of this git revision (fp32, eager, all threads)")
    parser.add_argument("--json", type=Path, default=RESULTS / "train_step.json", help="default: %(default)s")
    args = parser.parse_args(argv)

    rows = []
    for preset in args.presets:
        runners = [Runner(s, args.horizon) for s in settings_for(preset, args.batches, args.default_batch,
                                                                  args.threads)]
        parallel = parallel_settings(preset, args.default_batch, args.threads, args.processes)
        commands = None
        if parallel:  # one follower process serves every data-parallel setting (world 2 only)
            if {s.processes for s in parallel} != {2}:
                raise SystemExit("--processes: this benchmark runs 1 or 2 processes")
            commands, follower_end = multiprocessing.Pipe()
            replica, followers = start_followers(_follow, 2, parallel, args.horizon, follower_end)
            runners += [Runner(s, args.horizon, replica=replica, follower=_Relay(commands, i))
                        for i, s in enumerate(parallel)]
        if args.baseline_ref:
            runners.append(Runner(Setting(preset, "fp32", False, max(args.threads), args.default_batch),
                                  args.horizon, args.baseline_ref))
        steps = {}
        # warm-up (compiles), then size a block to about --block-seconds
        for runner in tqdm(runners, desc=f"{preset} warm-up", unit="setting"):
            runner.run(3)
            steps[runner] = max(1, round(args.block_seconds / runner.run(1)))
        times: dict[Runner, list[float]] = {r: [] for r in runners}
        for _ in tqdm(range(args.rounds), desc=f"{preset} rounds", unit="round"):
            for runner in runners:
                times[runner].append(runner.run(steps[runner]))
        reference = runners[-1] if args.baseline_ref else next(r for r in runners if r.setting == Setting(
            preset, "fp32", False, max(args.threads), args.default_batch))
        base_rate = reference.setting.batch / statistics.median(times[reference])
        for runner, seconds in times.items():
            rate = runner.setting.batch / statistics.median(seconds)
            rows.append({**asdict(runner.setting), "network": runner.ref or "current", "windows_per_s": rate,
                         "step_ms": 1000 * statistics.median(seconds),
                         "spread": (max(seconds) - min(seconds)) / statistics.median(seconds),
                         "vs_reference": rate / base_rate})
        if commands is not None:
            commands.send(None)
            if followers.join():
                raise SystemExit("the data-parallel follower failed")
            replica.close()
        del runners

    print(f"CPU: {platform.processor() or platform.machine()}, bf16 unit: {bf16_unit() or 'none'}, "
          f"torch {torch.__version__}, horizon {args.horizon}\n")
    reference = f"the network and step at {args.baseline_ref}" if args.baseline_ref else "fp32 eager"
    print(f"| preset | network | precision | compile | processes x threads | batch | windows/s | step ms "
          f"| vs {reference} |\n|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['preset']} | {row['network']} | {row['precision']} | {'on' if row['compile'] else 'off'} "
              f"| {row['processes']} x {row['threads']} | {row['batch']} | {row['windows_per_s']:.0f} | "
              f"{row['step_ms']:.1f} | {row['vs_reference']:.2f}x |")
    write_json(args.json, {"bf16_unit": bf16_unit(), "torch": torch.__version__, "rows": rows})


if __name__ == "__main__":
    main()
