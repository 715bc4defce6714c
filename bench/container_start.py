"""Cold start of service images: container start to the first 200 from /readyz, the images taken in turn so that
each sees the same host; the host's steal time and other processes' CPU in the 3 s before the run (during it,
the containers are the load).

    python -m bench.container_start mgcn-service:before mgcn-service:after --repeats 5

Runs `podman` as the caller's environment configures it (CONTAINERS_CONF, CONTAINERS_STORAGE_CONF), each container
read-only on the host network at --port. Writes bench/results/container_start.json (one key per image list).
"""

from __future__ import annotations

import statistics
import subprocess
import time

from bench.host import HostSample, host_report
from bench.records import RESULTS, command_line, update_key
from mgcn_client import MotionClient

TIMEOUT_S = 600.0


def cold_start_s(image: str, port: int) -> float:
    """Seconds from `podman run` to the first ready answer; the container is removed afterwards."""
    name = f"mgcn-cold-start-{port}"
    started = time.perf_counter()
    subprocess.run(["podman", "run", "-d", "--rm", "--name", name, "--network", "host", "--read-only", "--tmpfs",
                    "/tmp", "-e", f"MGCN_PORT={port}", image], check=True, capture_output=True)
    try:
        with MotionClient(f"http://127.0.0.1:{port}") as client:
            client.wait_ready(TIMEOUT_S, poll_s=0.02)
        return time.perf_counter() - started
    finally:
        subprocess.run(["podman", "rm", "-f", "-t", "5", name], check=False, capture_output=True)


def main() -> None:
    parser = command_line("bench.container_start", __doc__)
    parser.add_argument("images", nargs="+")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--port", type=int, default=18779)
    args = parser.parse_args()
    before = HostSample.now()
    time.sleep(3.0)
    host = host_report(before, HostSample.now(), 0.0, 3.0)
    cold: dict[str, list[float]] = {image: [] for image in args.images}
    for _ in range(args.repeats):
        for image in args.images:
            cold[image].append(cold_start_s(image, args.port))
    result = {"repeats": args.repeats, "host": host,
              "median_s": {image: round(statistics.median(times), 3) for image, times in cold.items()},
              "all_s": {image: [round(t, 3) for t in times] for image, times in cold.items()}}
    update_key(RESULTS / "container_start.json", " ".join(args.images), result)
    for image, median in result["median_s"].items():
        print(f"{image}: median {median:.2f} s to /readyz over {args.repeats} starts")
    print(f"host before the run: steal {host['steal_fraction']:.1%}, other processes {host['foreign_cores']:.2f} cores"
          + ("" if host["quiet"] else "  NOT QUIET"))


if __name__ == "__main__":
    main()
