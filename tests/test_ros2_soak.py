"""fscbf.ros2: a short soak of the filter node beside the sim node, under every fault kind
(issue 27, item 5; the 10-minute one is `python benchmarks/soak_ros2.py`).

The soak runs as a subprocess (the nodes in processes of their own, its ROS driver in a
third), on this host only (`ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`, its own
`ROS_DOMAIN_ID`). Every command the filter published must be the library's step on the
inputs the node reports it used, or a zero with a reason, and the node must never die.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import requires

ROOT = Path(__file__).resolve().parents[1]
SOAK = ROOT / "benchmarks" / "soak_ros2.py"


@pytest.mark.slow  # ~35 s on 2 cores: two nodes start and compile, 15 s of soak, the check
def test_a_short_soak_has_no_wrong_command_and_no_death(tmp_path):
    requires("rclpy", "ros2")
    out = tmp_path / "soak.json"
    env = {**os.environ, "ROS_DOMAIN_ID": str(51 + os.getpid() % 50)}
    cmd = [sys.executable, str(SOAK), "--duration", "15", "--per-kind", "2", "--seed", "3",
           "--controller", "cbf-qp", "--json", str(out)]  # fmt: skip
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["seed"] == 3 and "| wrong commands | 0 |" in r.stdout
    # every fault kind was injected, a few times, and every subscribed type mutated
    assert all(n == 2 for n in res["faults_injected"].values()), res["faults_injected"]
    mutated = {k.split(": ")[0] for k in res["mutations"]}
    assert mutated == {"odom", "scan", "humans", "velocities", "nominal"}
    # the node answered, rejected the bad inputs by reason, and never died
    assert res["commands_answered"] > 0 and res["rejected"] > 0
    assert any(k.startswith("scan: empty scan") for k in res["rejections"])
    assert res["deaths"] == 0 and res["sim_deaths"] == 0, res["death_log"]
    # every command was checked, none is wrong
    chk = res["check"]
    assert res["wrong_commands"] == 0, chk["wrong_examples"]
    assert chk["checked"] == res["paired"] > 0 and chk["recomputed"] > 0
    assert res["unpaired_states"] == 0
    # an odometry silence longer than source_timeout stops the robot, a shorter one not
    sil = res["odometry_silences"]
    assert sil["stopped"] == sil["longer_than_timeout"]
    assert sil["stopped_when_shorter"] == 0
