"""Starts each process of a run with the run's ROS environment, restarts crashed ones, stops all cleanly.

    python -m deploy.supervisor --config run.toml                  # the whole run on this machine
    python -m deploy.supervisor --config run.toml --only sim       # only role "sim" (sim0, sim1, ...) here
    python -m deploy.supervisor --config run.toml --dry-run        # print the process table and exit

A run lives in one directory (runs/<name>/): config.json (the resolved configuration), weights.key,
logs/<process>.log (stdout and stderr of every start), ros_log/ (ROS_LOG_DIR), metrics/, and events.jsonl
(one JSON line per start, exit, restart, give-up and stop). Ctrl-C or SIGTERM stops the processes: SIGINT,
then SIGTERM after stop_timeout_s, then SIGKILL after as long again. A process that exits 0 is done; one that
fails restarts with exponential backoff, and after restart.max_restarts failures the supervisor stops the run
and exits 1.
"""
import argparse
import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from deploy.config import (FASTDDS_PROFILE, REPO, RestartPolicy, RunConfig, load_run_config, role_of,
                           run_config_from_dict, run_processes)
from msgs_py.weights_key import KEY_FILE_ENV, new_weights_key, write_key_file

POLL_S = 0.05


@dataclass
class Process:
    """One supervised process and its restart state."""

    name: str
    argv: list[str]
    popen: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.0
    restart_at: float | None = None
    finished: bool = False


def make_run_dir(config: RunConfig, run_dir: Path | None = None) -> Path:
    """Create the run directory with its config copy and weights key; returns its path."""
    if run_dir is None:
        name = config.name or f"{datetime.now(timezone.utc):%Y%m%d-%H%M%S}-{config.task}"
        run_dir = Path(config.runs_dir if Path(config.runs_dir).is_absolute() else REPO / config.runs_dir) / name
    run_dir = Path(run_dir).resolve()  # processes run in the repository root, not in the caller's directory
    for sub in ("logs", "ros_log", "metrics"):
        (run_dir / sub).mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    if not config.weights_key_file and not (run_dir / "weights.key").exists():
        write_key_file(run_dir / "weights.key", new_weights_key())
    return run_dir


def run_environment(config: RunConfig, run_dir: Path, domain_id: int) -> dict[str, str]:
    """The environment every process of the run gets."""
    env = dict(os.environ)
    # The ROS wheels' bootstrapper re-executes Python with its library path unless this flag is set; a child
    # must run it for its own interpreter rather than trust the parent's.
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    env.pop("ROS_STATIC_PEERS", None)
    env.update({
        "ROS_AUTOMATIC_DISCOVERY_RANGE": config.discovery_range,
        "ROS_DOMAIN_ID": str(domain_id),
        "ROS_LOG_DIR": str(run_dir / "ros_log"),
        "AMENT_PREFIX_PATH": sys.prefix,
        "RMW_IMPLEMENTATION": env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"),
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")])),
        "PYTHONUNBUFFERED": "1",
        "OMP_WAIT_POLICY": env.get("OMP_WAIT_POLICY", "PASSIVE"),
        "FASTRTPS_DEFAULT_PROFILES_FILE": env.get("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE)),
        "PRECONTROL_RUN_DIR": str(run_dir),
        KEY_FILE_ENV: config.weights_key_file or str(run_dir / "weights.key"),
    })
    if config.static_peers:
        env["ROS_STATIC_PEERS"] = ";".join(config.static_peers)
    return env


def has_exited(popen: subprocess.Popen) -> bool:
    """Whether the process has exited; if so, first kill what it left in its process group (the workers of
    a crashed node), then reap it. Before the reaping its pid cannot be reused, so the group is still its own."""
    if os.waitid(os.P_PID, popen.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
        return False
    try:
        os.killpg(popen.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    popen.wait()
    return True


def say(text: str) -> None:
    """Write to the terminal, if there still is one: a closed stdout (the pipe's reader gone) must not end
    supervision; events.jsonl and the logs keep the record."""
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:  # from now on to /dev/null, which also lets the exit's final flush succeed
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


class Supervisor:
    def __init__(self, processes: dict[str, list[str]], run_dir: Path, env: dict[str, str],
                 restart: RestartPolicy, stop_timeout_s: float, finish_with: list[str] = (), echo: list[str] = ()):
        self.processes = [Process(name, [arg.replace("{run_dir}", str(run_dir)) for arg in argv])
                          for name, argv in processes.items()]
        self.run_dir, self.env, self.restart, self.stop_timeout_s = run_dir, env, restart, stop_timeout_s
        self.finish_with = set(finish_with)
        self.echo = {p.name: 0 for p in self.processes if p.name in echo or role_of(p.name) in echo}
        """process name -> how far its log has been echoed to this terminal"""
        self.stop_requested = False

    def event(self, event: str, process: Process | None = None, **details) -> None:
        record = {"time": round(time.time(), 3), "event": event, **({"process": process.name} if process else {}),
                  **details}
        with open(self.run_dir / "events.jsonl", "a") as events:
            events.write(json.dumps(record) + "\n")
        say(f"[supervisor] {event} {process.name if process else ''} "
            f"{' '.join(f'{k}={v}' for k, v in details.items())}\n")

    def start(self, process: Process) -> None:
        with open(self.run_dir / "logs" / f"{process.name}.log", "ab") as log:
            log.write(f"--- start {datetime.now(timezone.utc).isoformat()}: {' '.join(process.argv)}\n".encode())
            log.flush()
            # Own session: a terminal's Ctrl-C reaches the supervisor only, which stops children in order,
            # and signals to the process group also reach a node's own worker processes.
            process.popen = subprocess.Popen(process.argv, cwd=REPO, env=self.env, stdout=log,
                                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                             start_new_session=True)
        process.started_at, process.restart_at = time.monotonic(), None
        self.event("start", process, pid=process.popen.pid)

    def on_exit(self, process: Process, returncode: int) -> bool:
        """Book an exited process; False when it has failed too often and the run must stop."""
        ran_s = time.monotonic() - process.started_at
        self.event("exit", process, returncode=returncode, ran_s=round(ran_s, 2))
        process.popen = None
        if returncode < 0:
            # A killed Fast DDS participant leaves its shared-memory segments behind.
            subprocess.run([str(Path(sys.prefix) / "bin" / "fastdds"), "shm", "clean"], capture_output=True)
        if returncode == 0:
            process.finished = True
            return True
        if process.restarts >= self.restart.max_restarts:
            self.event("give_up", process, restarts=process.restarts)
            return False
        if ran_s >= self.restart.stable_after_s or process.backoff_s == 0.0:
            process.backoff_s = self.restart.backoff_s
        else:
            process.backoff_s = min(2 * process.backoff_s, self.restart.max_backoff_s)
        process.restarts += 1
        process.restart_at = time.monotonic() + process.backoff_s
        self.event("restart_scheduled", process, delay_s=process.backoff_s, restart=process.restarts)
        return True

    def run(self) -> int:
        """Supervise until stopped (0), all processes finished (0) or one gave up (1). SIGHUP (the terminal or
        ssh session gone) stops like SIGINT and SIGTERM: the children run in sessions of their own, so nothing
        else would stop them. Whatever ends the loop, even an error, the children are stopped."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self.request_stop)
        healthy, reason = True, "error"
        try:
            for process in self.processes:
                self.start(process)
            while not self.stop_requested and healthy:
                now = time.monotonic()
                for process in self.processes:
                    if process.popen is not None and has_exited(process.popen):
                        healthy = self.on_exit(process, process.popen.returncode) and healthy
                    elif process.restart_at is not None and now >= process.restart_at:
                        self.start(process)
                if all(process.finished for process in self.processes):
                    break
                if any(p.finished and (p.name in self.finish_with or role_of(p.name) in self.finish_with)
                       for p in self.processes):
                    self.event("finished", reason="a finish_with process is done")
                    break
                self.echo_logs()
                time.sleep(POLL_S)
            reason = "signal" if self.stop_requested else "end"
        finally:
            self.stop_all(reason)
        self.echo_logs()
        return 0 if healthy else 1

    def echo_logs(self) -> None:
        """Print what the echoed processes wrote to their logs since the last call (their progress lines)."""
        for name, offset in self.echo.items():
            path = self.run_dir / "logs" / f"{name}.log"
            if not path.exists():
                continue
            with open(path, "rb") as log:
                log.seek(offset)
                text = log.read()
            end = text.rfind(b"\n") + 1  # whole lines only
            if end:
                say(text[:end].decode(errors="replace"))
                self.echo[name] = offset + end

    def request_stop(self, signum, frame) -> None:
        self.stop_requested = True

    def stop_all(self, reason: str) -> None:
        def running(process: Process) -> bool:
            return process.popen is not None and process.popen.returncode is None and not has_exited(process.popen)

        stopping = [p for p in self.processes if running(p)]
        self.event("stop", reason=reason, running=[p.name for p in stopping])
        for sig, timeout_s in ((signal.SIGINT, self.stop_timeout_s), (signal.SIGTERM, self.stop_timeout_s),
                               (signal.SIGKILL, self.stop_timeout_s)):
            for process in stopping:
                try:
                    os.killpg(process.popen.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and any([running(p) for p in stopping]):
                time.sleep(POLL_S)
            for process in [p for p in stopping if not running(p)]:
                self.event("stopped", process, signal=sig.name, returncode=process.popen.returncode)
            stopping = [p for p in stopping if running(p)]
            if not stopping:
                return


def select(processes: dict[str, list[str]], only: list[str]) -> dict[str, list[str]]:
    """The processes named in `only`, by process name (sim1) or role (sim); all when `only` is empty."""
    if not only:
        return processes
    chosen = {name: argv for name, argv in processes.items() if name in only or role_of(name) in only}
    if not chosen:
        raise SystemExit(f"--only {only} matches no process; processes: {sorted(processes)}")
    return chosen


def parse_override(text: str) -> tuple[str, object]:
    name, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"--set needs FIELD=VALUE, got {text!r}")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Run precontrol's processes under supervision.")
    parser.add_argument("--config", type=Path, required=True, help="run configuration (.json or .toml)")
    parser.add_argument("--only", nargs="+", default=[], metavar="ROLE",
                        help="start only these roles or process names (one machine of a multi-machine run)")
    parser.add_argument("--run-dir", type=Path, help="run directory (default: <runs_dir>/<name>)")
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar="FIELD=VALUE",
                        help="override top-level config fields; VALUE is JSON, else a string (encoder=random)")
    parser.add_argument("--dry-run", action="store_true", help="print the processes and the environment, start none")
    args = parser.parse_args(argv)
    config = load_run_config(args.config)
    if args.set:
        config = run_config_from_dict({**dataclasses.asdict(config), **dict(parse_override(o) for o in args.set)})
    processes = select(run_processes(config), args.only)
    domain_id = config.domain_id if config.domain_id >= 0 else random.randint(1, 101)
    if args.dry_run:
        print(json.dumps({"domain_id": domain_id, "processes": processes}, indent=2))
        return 0
    run_dir = make_run_dir(dataclasses.replace(config, domain_id=domain_id), args.run_dir)
    env = run_environment(config, run_dir, domain_id)
    print(f"[supervisor] run directory {run_dir}, ROS_DOMAIN_ID={domain_id}", flush=True)
    return Supervisor(processes, run_dir, env, config.restart, config.stop_timeout_s, config.finish_with,
                      config.echo).run()


if __name__ == "__main__":
    sys.exit(main())
