"""Two "machines" as network namespaces joined by a veth pair: the supervisor runs one role on machine A
(`--only`, static_peers = B), a listener on machine B hears it only through ROS_STATIC_PEERS. Needs
permission to create network namespaces (root or CAP_NET_ADMIN); skipped otherwise.

Both namespaces share this host's /dev/shm, so Fast DDS may carry the data over shared memory once discovery
(which here can only cross the veth) has matched the endpoints: the test proves discovery and configuration,
not UDP data throughput.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LISTEN = ("import json, sys; sys.path[:0] = ['tests', '.']; from listener import Listener\n"
          "with Listener('remote_listener') as listener:\n"
          "    listener.listen('/remote/count')\n"
          "    heard = listener.spin_until(lambda: listener.messages['/remote/count'], timeout=float(sys.argv[1]))\n"
          "    print(json.dumps(listener.messages['/remote/count'][-1] if heard else None))\n")


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) to create network namespaces")
    tag = f"pc{os.getpid() % 100000}"
    host_a, host_b = f"{tag}a", f"{tag}b"
    subnet = f"10.{200 + os.getpid() % 50}.{os.getpid() % 250}"
    created = ip("netns", "add", host_a)
    if created.returncode != 0:
        pytest.skip(f"cannot create network namespaces here: {created.stderr.strip()}")
    try:
        steps = [("netns", "add", host_b),
                 ("link", "add", f"{tag}va", "type", "veth", "peer", "name", f"{tag}vb"),
                 ("link", "set", f"{tag}va", "netns", host_a), ("link", "set", f"{tag}vb", "netns", host_b),
                 ("-n", host_a, "addr", "add", f"{subnet}.1/24", "dev", f"{tag}va"),
                 ("-n", host_b, "addr", "add", f"{subnet}.2/24", "dev", f"{tag}vb"),
                 ("-n", host_a, "link", "set", f"{tag}va", "up"), ("-n", host_b, "link", "set", f"{tag}vb", "up"),
                 ("-n", host_a, "link", "set", "lo", "up"), ("-n", host_b, "link", "set", "lo", "up")]
        for step in steps:
            result = ip(*step)
            assert result.returncode == 0, f"ip {' '.join(step)}: {result.stderr}"
        yield (host_a, f"{subnet}.1"), (host_b, f"{subnet}.2")
    finally:
        ip("netns", "del", host_a)
        ip("netns", "del", host_b)


def listen_in(host: str, static_peers: str | None, timeout: float) -> dict | None:
    env = {k: v for k, v in os.environ.items() if k != "ROS_STATIC_PEERS"}
    if static_peers:
        env["ROS_STATIC_PEERS"] = static_peers
    out = subprocess.run(["ip", "netns", "exec", host, sys.executable, "-c", LISTEN, str(timeout)], cwd=REPO,
                         env=env, capture_output=True, text=True, timeout=timeout + 30)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def supervise_in(host: str, tmp_path: Path, name: str, static_peers: list[str]) -> subprocess.Popen:
    config = tmp_path / f"{name}.json"
    config.write_text(json.dumps({
        "graph": False, "domain_id": int(os.environ["ROS_DOMAIN_ID"]), "static_peers": static_peers,
        "processes": {"talker": ["{python}", "tests/talker_node.py", "--ros-args", "-r", "__ns:=/remote",
                                 "-p", f"label:={name}"],
                      "other": ["{python}", "-c", "import sys; sys.exit(7)"]}}))
    return subprocess.Popen(["ip", "netns", "exec", host, sys.executable, "-m", "deploy.supervisor", "--config",
                             str(config), "--run-dir", str(tmp_path / name), "--only", "talker"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop(supervisor: subprocess.Popen) -> None:
    supervisor.send_signal(2)
    output, _ = supervisor.communicate(timeout=20)
    assert supervisor.returncode == 0, output


def test_one_role_per_machine_over_static_peers(two_hosts, tmp_path):
    (host_a, address_a), (host_b, address_b) = two_hosts
    isolated = supervise_in(host_a, tmp_path, "isolated", static_peers=[])
    try:
        assert listen_in(host_b, None, timeout=6) is None, "heard across hosts with LOCALHOST and no static peers"
    finally:
        stop(isolated)

    peered = supervise_in(host_a, tmp_path, "peered", static_peers=[address_b])
    try:
        heard = listen_in(host_b, address_a, timeout=30)
        assert heard is not None, "nothing heard from the other namespace over ROS_STATIC_PEERS"
        assert heard["label"] == "peered"
        # Fast DDS answers a peer that announced itself, so one side listing the other is enough.
        assert listen_in(host_b, None, timeout=30) is not None, "one-sided static peers did not connect"
    finally:
        stop(peered)
    events = [json.loads(line) for line in (tmp_path / "peered" / "events.jsonl").read_text().splitlines()]
    assert [e["process"] for e in events if e["event"] == "start"] == ["talker"]
