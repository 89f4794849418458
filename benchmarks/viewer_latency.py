"""Latency of ``z3d view``: from "camera released" to "depth shown", with a browser connected.

Starts ``z3d view`` (default: the toy bundle, a bundled demo room) as a subprocess with its
control endpoint, connects a headless Chromium so that every update really goes out over the
websocket, then moves the virtual camera ``--moves`` times (a small orbit around the start
camera) and waits for each prediction to be shown. Per move it reports

- ``server``: the viewer's own measure, from the moment the camera was released (the control
  call, or the gizmo's drag end) to the moment the depth / uncertainty panels and the point
  cloud were handed to viser (``latency_s`` in ``GET /state``);
- ``model``: of that, the prediction alone (the method's call, lifting, camera checks);
- ``client``: the same seen from this script: the POST sent -> ``/state`` reports it shown
  (adds the endpoint round trips and the polling interval, ≤ 20 ms);
- ``browser`` (with a browser): released -> Chromium put the new depth PNG on the page (a
  MutationObserver stamps the ``<img>``'s new ``src`` with the wall clock, compared with the
  viewer's wall-clock release time: the whole path, websocket and browser included).

    PYTHONPATH=src python3 benchmarks/viewer_latency.py --samples 4 --steps 10 --moves 12

It prints the CPU count, torch threads and the load average before and after, since the
numbers move with whatever else runs on the machine.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _orbit(start: np.ndarray, k: int) -> np.ndarray:
    """The start camera yawed by ±4..12° and stepped 0.1 along x: a small, different move each time."""
    a = np.deg2rad((4 + 2 * (k % 5)) * (1 if k % 2 else -1))
    step = np.eye(4)
    step[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    step[0, 3] = 0.1 * ((k % 3) - 1)
    return step @ start


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", default="toy")
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument("--steps", type=int, default=None, help="default: the viewer's DEFAULT_NUM_STEPS")
    parser.add_argument("--moves", type=int, default=12)
    parser.add_argument("--threads", type=int, default=None, help="default: torch's (all cores)")
    parser.add_argument("--no-browser", action="store_true", help="time without a connected browser")
    args = parser.parse_args()

    from z3d.viewer import browser
    from z3d.viewer.control import wait_until_up
    from z3d.viewer.engine import DEFAULT_NUM_STEPS

    steps = args.steps or DEFAULT_NUM_STEPS
    port, control_port = _free_port(), _free_port()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable, "-m", "z3d.cli.main", "view", "--model", args.model, "--port", str(port),
            "--control-port", str(control_port), "--samples", str(args.samples), "--steps", str(steps),
            "--out", str(Path(tmp) / "out"),
        ]  # fmt: skip
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        driver = None
        try:
            client = wait_until_up(control_port, process=process)
            first = client.wait_shown(1, timeout=120)
            panel = None
            if not args.no_browser:
                driver = browser.open_chromium(client.state()["url"])
                panel = browser.wait_for(
                    lambda: browser.find_panel_image(driver, "Predicted depth"),
                    timeout=60,
                    what="depth panel",
                )
                browser.watch_panel(driver, "Predicted depth")
            start = np.asarray(first["cam_from_world"])
            server, run, seen, shown_in_browser = [], [], [], []
            client.wait_shown(client.move(_orbit(start, 0)), timeout=120)  # warm-up, not timed
            for k in range(1, args.moves + 1):
                seen_updates = len(browser.panel_updates(driver)) if panel is not None else 0
                sent = time.perf_counter()
                request_id = client.move(_orbit(start, k))
                shown = client.wait_shown(request_id, timeout=120)
                seen.append(time.perf_counter() - sent)
                server.append(shown["latency_s"])
                run.append(shown["run_s"])
                if panel is not None:
                    updates = browser.wait_for(
                        lambda n=seen_updates: browser.panel_updates(driver)[n:] or None,
                        timeout=60, interval=0.05, what="panel update",
                    )  # fmt: skip
                    shown_in_browser.append(updates[-1] - shown["released_epoch"])
        finally:
            if driver is not None:
                driver.quit()
            process.send_signal(signal.SIGINT)
            process.wait(timeout=60)
    load_after = os.getloadavg()

    def summary(name: str, xs: list[float]) -> str:
        xs = sorted(xs)
        p90 = xs[min(len(xs) - 1, int(round(0.9 * (len(xs) - 1))))]
        return f"{name:8s} median {statistics.median(xs):.2f} s  p90 {p90:.2f} s  min {xs[0]:.2f}  max {xs[-1]:.2f}"

    print(f"z3d view latency: model {args.model}, {args.samples} samples x {steps} steps, {args.moves} moves")
    threads = args.threads or "torch's default"
    print(f"cpus {os.cpu_count()}, torch threads {threads}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, "
          f"load average before {load_before[0]:.2f} / after {load_after[0]:.2f} (1 min)")  # fmt: skip
    print(summary("server", server))
    print(summary("model", run) + "   (of which: the prediction itself)")
    print(summary("client", seen))
    if shown_in_browser:
        print(summary("browser", shown_in_browser))
    print("per move (server): " + " ".join(f"{x:.2f}" for x in server))


if __name__ == "__main__":
    main()
