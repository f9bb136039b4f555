#!/usr/bin/env python3
"""Reads the arm's joints and TCP pose with SDU's ur_rtde package, as any UR client would.

    pip install ur_rtde
    python3 scripts/ur_rtde_read.py [HOST]      # default 127.0.0.1

It connects an `RTDEReceiveInterface` with its default variable list (ur_rtde always
uses port 30004) to a UR controller or to `rats rig serve --sim`, and prints one JSON
object: actual_q (rad), actual_TCP_pose (m, rotation vector), robot_mode, safety_mode,
timestamp. Exit status 0 when the values were read.
"""
import json
import sys

import rtde_receive


def main() -> int:
    host = sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1"
    r = rtde_receive.RTDEReceiveInterface(host)
    try:
        out = {
            "actual_q": list(r.getActualQ()),
            "actual_TCP_pose": list(r.getActualTCPPose()),
            "robot_mode": r.getRobotMode(),
            "safety_mode": r.getSafetyMode(),
            "timestamp": r.getTimestamp(),
        }
    finally:
        r.disconnect()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
