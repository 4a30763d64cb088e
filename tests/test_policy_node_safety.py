"""The policy node's other safety paths, in real processes over real DDS: a policy that outputs NaN holds and
never publishes a non-finite value; dry run publishes only to its shadow topic (here as JointTrajectory);
other image encodings and joint states that lack the policy's joints are refused and reported; malformed
messages are counted and the node keeps running; remapping works; the robot's own joint names (robot_joints) map onto the policy's."""
import json
import math

import numpy as np
import pytest
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from msgs_py.image import numpy_to_image
from msgs_py.joints import joint_state_msg
from policy_fixtures import make_bundle
from policy_probe import Probe, start_policy_node, start_standin, stop

ARM = [f"panda_joint{i}" for i in range(1, 8)]
FR3_JOINTS = [f"fr3_joint{i}" for i in range(1, 8)] + ["fr3_finger_joint1", "fr3_finger_joint2"]
HOME = np.array([0.0, -0.791, 0.0, -2.098, 0.0, 2.092, -2.356, 0.035, 0.035])


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("policy_safety")
    nan_bundle = make_bundle(tmp / "nan", [math.nan] * 9)
    ok_bundle = make_bundle(tmp / "ok")
    standin = start_standin(tmp / "standin.log")
    nan_node = start_policy_node(nan_bundle, tmp / "nan.log", f"command_joints:=[{', '.join(ARM[::-1])}]",
                                 "rate_hz:=20.0", "status_rate_hz:=10.0", "require_arming:=false")
    dry_node = start_policy_node(ok_bundle, tmp / "dry.log", "dry_run:=true", "output:=joint_trajectory",
                                 f"robot_joints:=[{', '.join(FR3_JOINTS)}]",
                                 "image_topic:=/probe/camera", "rate_hz:=20.0", "status_rate_hz:=10.0",
                                 remaps=("__node:=policy_dry", "/joint_states:=/probe/joint_states"))
    probe = Probe()
    try:
        yield probe, tmp
    finally:
        probe.close()
        codes = stop(nan_node), stop(dry_node), stop(standin)
        logs = {name: (tmp / f"{name}.log").read_text() for name in ("nan", "dry")}
        assert codes == (0, 0, 0), f"exit codes {codes}\n{logs}"
        assert all("Traceback" not in log for log in logs.values()), logs


def test_nan_policy_holds_and_never_publishes_non_finite(graph):
    probe, tmp = graph
    standin_state = probe.record(String, "/standin_robot/state")
    assert probe.spin_until(lambda: "non-finite" in probe.status.get("reason", ""), timeout=120), \
        f"{probe.status}\n{(tmp / 'nan.log').read_text()}"
    assert probe.status["state"] == "holding"
    assert probe.spin_until(lambda: len(probe.commands) >= 10, timeout=5)
    commands = np.array([c for _, c in probe.commands])
    assert np.all(np.isfinite(commands))
    np.testing.assert_array_equal(commands, np.tile(HOME[:7][::-1], (len(commands), 1)))  # held at home
    assert probe.spin_until(lambda: probe.status["counts"]["non_finite"] > 10, timeout=5)
    assert probe.spin_until(lambda: standin_state, timeout=5)
    assert json.loads(standin_state[-1][1].data)["dropped"] == 0
    assert "state holding: the policy produced a non-finite target" in (tmp / "nan.log").read_text()


def test_dry_run_refusals_and_remapping(graph):
    probe, tmp = graph
    statuses = probe.record(String, "/policy_dry/status")
    shadow = probe.record(JointTrajectory, "/policy_dry/dry_run_commands")
    camera = probe.node.create_publisher(Image, "/probe/camera", qos_profile_sensor_data)
    joints = probe.node.create_publisher(JointState, "/probe/joint_states", qos_profile_sensor_data)
    status = lambda: json.loads(statuses[-1][1].data) if statuses else {}
    # require_arming (the default): e-stopped until an operator resets, even before any input.
    assert probe.spin_until(lambda: status().get("state") == "estopped", timeout=120), (tmp / "dry.log").read_text()
    assert status()["reason"].startswith("not armed")
    reset = probe.call(Trigger, "/policy_dry/reset", Trigger.Request())
    assert reset.success and reset.message == "e-stop released"
    assert probe.spin_until(lambda: status().get("state") == "waiting", timeout=5)

    # Joint states without the fingers and mono8 images: refused, reported, nothing commanded.
    arm_only = joint_state_msg(FR3_JOINTS[:7], HOME[:7], np.zeros(7))  # the robot's names (robot_joints)
    mono = numpy_to_image(np.zeros((48, 64), np.uint8), "mono8")
    probe.spin_publishing(2.0, 0.05, lambda: (joints.publish(arm_only), camera.publish(mono)))
    probe.spin_for(0.3)
    s = status()
    assert s["state"] == "waiting" and s["missing_joints"] == ["fr3_finger_joint1", "fr3_finger_joint2"]
    assert s["counts"]["rejected_images"] > 5 and s["malformed_messages"]["/probe/joint_states"] > 5
    assert not shadow

    # A malformed image (too few bytes), then good input in another order with an extra joint: dry-run commands.
    bad = numpy_to_image(np.zeros((48, 64, 3), np.uint8), "rgb8")
    bad.data = bytes(100)
    camera.publish(bad)
    names = ["extra_joint", *FR3_JOINTS[::-1]]
    full = joint_state_msg(names, np.concatenate([[0.5], HOME[::-1]]), np.zeros(10))
    rgb = numpy_to_image(np.full((48, 64, 3), 128, np.uint8), "rgb8")
    probe.spin_publishing(2.0, 0.05, lambda: (joints.publish(full), camera.publish(rgb)))
    s = status()
    assert s["state"] == "running" and s["dry_run"] and s["mode"] == "dry-run" and s["missing_joints"] == []
    assert s["malformed_messages"]["/probe/camera"] == 1
    assert len(shadow) >= 20
    trajectory = shadow[-1][1]
    assert list(trajectory.joint_names) == FR3_JOINTS
    point = trajectory.points[0]
    assert np.all(np.isfinite(point.positions)) and point.time_from_start.nanosec == 50_000_000
    # The "robot" (this probe) never follows, so the tracking limit (0.2) keeps commands near its position.
    assert np.max(np.abs(np.array(point.positions) - HOME)) <= 0.2 + 1e-9
    # Dry run: the node has no publisher on the controller's topic.
    publishers = probe.node.get_publishers_info_by_topic("/forward_position_controller/commands")
    assert [p.node_name for p in publishers] == ["policy"]
    assert "refusing camera images with encoding 'mono8'" in (tmp / "dry.log").read_text()


def test_refuses_to_start_on_an_altered_bundle_or_bad_parameters(graph, tmp_path):
    probe, tmp = graph
    altered = tmp_path / "altered"
    altered.mkdir()
    for f in (tmp / "ok" / "bundle").iterdir():
        (altered / f.name).write_bytes(f.read_bytes())
    (altered / "bundle.json").write_text((altered / "bundle.json").read_text().replace('"velocity_scale": 0.1',
                                                                                     '"velocity_scale": 1.0'))
    node = start_policy_node(altered, tmp_path / "altered.log")
    assert node.wait(timeout=120) == 2
    log = (tmp_path / "altered.log").read_text()
    assert "refusing policy bundle" in log and "bundle.json does not match its sha256" in log
    assert "Traceback" not in log
    node = start_policy_node(tmp / "ok" / "bundle", tmp_path / "joints.log", "command_joints:=[panda_joint1, wrist]")
    assert node.wait(timeout=120) == 2
    assert "command_joints ['wrist'] are not joints of the policy" in (tmp_path / "joints.log").read_text()
