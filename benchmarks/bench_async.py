"""Async inference figures: decisions per second through LeRobot's policy server against direct
`select_action` in the same run, and the robot client's action-queue occupancy.

1. Direct: the checkpoint and its processors in this process decide on `mobilevla_sim` observations the way
   `lerobot-rollout` hands them over (`--decisions` decisions, `n_action_steps=1`).
2. Served: `python -m lerobot_mobilevla.deploy.policy_server` in a subprocess on 127.0.0.1 and LeRobot's own
   `RobotClient` (its class, driven as `robot_client.async_client` drives it: the control loop in the main thread) in this process with the sim robot,
   for `--seconds`, with the checkpoint's copy holding each decision for `--hold` steps (a chunk) at `--fps`,
   once per `--similarity-atols` value (the launcher's `--obs_similarity_atol`: 1 is LeRobot's own, 0 ours), the
   client aggregating overlapping chunks with `latest_only`.
   Decisions/s = server decisions over the time from the first to the last; queue occupancy = the client's
   queue length before each command it performs (LeRobot's own `action_queue_size`), and the share of control
   periods in which its queue was empty (the robot got no command), overall and from the first command on (without
   the start: the server's warm-up and first decision); decisions started before the queue was
   empty = the server's `must_go: False` decisions (on a timestep > 0).

Usage: ``OMP_NUM_THREADS=1 python benchmarks/bench_async.py [--decisions 10 --seconds 30 --hold 5 --fps 10
--similarity-atols 1,0]``
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "deploy"))

from deploy_helpers import CHECKPOINT, held_checkpoint  # noqa: E402

from lerobot_mobilevla.cli import docstring_parser  # noqa: E402


def direct(decisions: int, tmp: Path) -> float:
    """Decisions per second of select_action (+ pre/post-processing) in this process."""
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy
    from lerobot_mobilevla.robots import MobileVLASimRobot, MobileVLASimRobotConfig

    policy = MobileVLAR1Policy.from_pretrained(str(CHECKPOINT))
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(CHECKPOINT))
    robot = MobileVLASimRobot(MobileVLASimRobotConfig(image_size=64, calibration_dir=tmp / "calib_direct"))
    robot.connect()
    features = hw_to_dataset_features({k: v for k, v in robot.observation_features.items() if isinstance(v, tuple)},
                                      "observation")
    task = robot.instruction

    def step() -> None:
        frame = build_dataset_frame(features, robot.get_observation(), "observation")
        batch = pre(prepare_observation_for_inference(frame, torch.device("cpu"), task, robot.name))
        command = post(policy.select_action(batch))[0]
        robot.send_action(dict(zip(robot.action_features, command.tolist(), strict=True)))

    step()  # warm-up (first Open3D and generation calls)
    start = time.perf_counter()
    for _ in range(decisions):
        step()
    rate = decisions / (time.perf_counter() - start)
    robot.disconnect()
    return rate


def served(seconds: float, hold: int, fps: int, tmp: Path, atol: float) -> dict:
    tmp = tmp / f"served_atol{atol:g}"
    tmp.mkdir()
    os.chdir(tmp)  # LeRobot's async loggers write ./logs/ (the client's on import)
    from lerobot.async_inference.configs import RobotClientConfig
    from lerobot.async_inference.robot_client import RobotClient

    from lerobot_mobilevla.robots import MobileVLASimRobotConfig

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = (tmp / "server.log").open("w+")
    server = subprocess.Popen([sys.executable, "-m", "lerobot_mobilevla.deploy.policy_server", "--host=127.0.0.1",
                               f"--port={port}", f"--fps={fps}", f"--obs_similarity_atol={atol}"],
                              stdout=log, stderr=subprocess.STDOUT)
    try:
        while "PolicyServer started" not in Path(log.name).read_text():
            if server.poll() is not None:
                raise SystemExit(f"the policy server exited: {Path(log.name).read_text()[-2000:]}")
            time.sleep(0.5)
        robot = MobileVLASimRobotConfig(image_size=64, fps=fps, calibration_dir=tmp / "calib_served")
        cfg = RobotClientConfig(policy_type="mobilevla_r1", pretrained_name_or_path=str(held_checkpoint(tmp, hold)),
                                robot=robot, actions_per_chunk=hold, server_address=f"127.0.0.1:{port}",
                                policy_device="cpu", chunk_size_threshold=0.5, fps=fps,
                                task="go to the yellow cylinder", aggregate_fn_name="latest_only")
        client = RobotClient(cfg)
        assert client.start(), "the robot client could not reach the server"
        receiver = threading.Thread(target=client.receive_actions, daemon=True)
        receiver.start()
        threading.Timer(seconds, client.shutdown_event.set).start()
        started = time.perf_counter()
        first_command = []  # when the first command was performed (the start: server warm-up, first decision)

        def watch() -> None:
            while not client.action_queue_size and not client.shutdown_event.is_set():
                time.sleep(0.005)
            first_command.append(time.perf_counter())

        threading.Thread(target=watch, daemon=True).start()
        client.control_loop(task=cfg.task)  # in this thread, as async_client runs it (the robot's GL context is here)
        elapsed = time.perf_counter() - started
        client.stop()
        receiver.join(timeout=30)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
    text = Path(log.name).read_text()
    stamps = [time.mktime(time.strptime(m, "%Y-%m-%d %H:%M:%S"))
              for m in re.findall(r"INFO (\S+ \S+) \S+ Action chunk #\d+ generated", text)]
    early = len([n for n in re.findall(r"Running inference for observation #(\d+) \(must_go: False\)", text) if int(n)])
    sizes = np.array(client.action_queue_size, dtype=float)  # LeRobot samples it before each action it performs
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 and stamps[-1] > stamps[0] else float("nan")
    periods = elapsed * fps  # control periods the loop ran (it sleeps to 1 / fps)
    steady = (started + elapsed - first_command[0]) * fps if first_command else 0.0  # periods from the first command
    return {"decisions": len(stamps), "early": early, "decisions_per_s": rate, "performed": int(sizes.size),
            "periods": periods,
            "queue_mean": float(sizes.mean()) if sizes.size else 0.0, "queue_max": int(sizes.max()) if sizes.size else 0,
            "idle_share": max(0.0, 1.0 - sizes.size / periods),
            "steady_idle_share": max(0.0, 1.0 - sizes.size / steady) if steady > 0 else float("nan")}


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--decisions", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--hold", type=int, default=5)
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument("--similarity-atols", default="1,0", help="comma-separated --obs_similarity_atol values")
    args = parser.parse_args(argv)
    atols = [float(a) for a in args.similarity_atols.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        rate_direct = direct(args.decisions, Path(tmp))
        runs = [(atol, served(args.seconds, args.hold, args.fps, Path(tmp), atol)) for atol in atols]
    print(f"direct select_action: {rate_direct:.2f} decisions/s")
    for atol, out in runs:
        print(f"through the server (--obs_similarity_atol={atol:g}; {args.hold}-step chunks, {args.fps} Hz, "
              f"{args.seconds:.0f} s): "
              f"{out['decisions_per_s']:.2f} decisions/s ({out['decisions']} decisions, {out['early']} started "
              f"before the queue was empty); {out['performed']} commands "
              f"performed in {out['periods']:.0f} control periods ({100 * out['idle_share']:.0f}% of them with an "
              f"empty queue: no command; {100 * out['steady_idle_share']:.0f}% from the first command on); queue before each performed command: mean {out['queue_mean']:.2f}, "
              f"max {out['queue_max']}")


if __name__ == "__main__":
    main()
