"""A policy-like client of `--robot.type=unitree_go2`, run in a subprocess by test_unitree_go2.py.

    python go2_client.py DOMAIN sequence   # connect; the command sequence of the test; go silent; disconnect
    python go2_client.py DOMAIN forever    # after a line on stdin: connect in a `with` block, move at 10 Hz
                                           # until killed (SIGTERM); the test starts it early (imports take s)
    python go2_client.py DOMAIN connect    # connect only (no Go2 on DOMAIN: the error)

Prints JSON lines: {"mark": name, "t": time.time()} at the points the test times against, and {"sent": vector, "t": ...}
after each command.
"""

import json
import sys
import time

from lerobot_mobilevla.cot import DEFAULT_ACTIONS
from lerobot_mobilevla.robots import UnitreeGo2, UnitreeGo2Config
from lerobot_mobilevla.robots.sim_robot import vector_to_action

WATCHDOG_S = 1.0  # a loaded 2-core CI run stalled this loop past 0.3 s between two commands: the watchdog's
# StopMove (rightly) came between the Hellos, and the test's sequence was not the one it checks
ID = DEFAULT_ACTIONS.index


def mark(name: str) -> None:
    print(json.dumps({"mark": name, "t": time.time()}), flush=True)


def send(robot: UnitreeGo2, vector, times: int = 3, period_s: float = 0.1) -> None:
    """`vector` sent `times` times, `period_s` apart, each send printed as {"sent": vector, "t": time.time()}."""
    for _ in range(times):
        robot.send_action(vector_to_action(vector))
        print(json.dumps({"sent": [float(v) for v in vector], "t": time.time()}), flush=True)
        time.sleep(period_s)


def main(domain: int, scenario: str) -> None:
    cfg = UnitreeGo2Config(domain_id=domain, network_interface="lo", watchdog_s=WATCHDOG_S, control_hz=20.0,
                           timeout_s=0.5 if scenario == "connect" else 2.0,
                           allowed_gestures=["hello"])
    robot = UnitreeGo2(cfg)
    if scenario == "connect":
        robot.connect()
        return
    if scenario == "forever":
        sys.stdin.readline()
        with robot:
            mark("connected")
            while True:
                send(robot, [0.4, 0.0, 0.0, ID("move")], times=1)
    robot.connect()
    mark("connected")
    send(robot, [0.3, 0.0, 0.0, ID("move")])
    send(robot, [5.0, -2.0, 9.0, ID("move")])  # out of limits: clamped to 0.5, -0.3, 0.8
    send(robot, [0.0, 0.0, 0.0, ID("hello")])  # one Hello, not three
    send(robot, [float("nan"), 0.0, 0.0, ID("move")], times=1)  # non-finite: stop
    send(robot, [0.2, 0.0, 0.0, ID("crawl")], times=1)  # refused: stop
    send(robot, [0.0, 0.0, 0.0, ID("jump")], times=1)  # not allowed: stop
    send(robot, [0.2, 0.1, -0.3, ID("move")], times=1, period_s=0.0)
    mark("silent")
    time.sleep(4 * WATCHDOG_S)
    mark("disconnect")
    robot.disconnect()


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2])
