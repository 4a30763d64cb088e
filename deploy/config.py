"""What a run is: the declarative run configuration (a JSON or TOML file) and the processes it implies.

    task = "FrankaReach"
    num_sim_nodes = 2
    envs_per_sim_node = 8
    [learner]              # ROS parameters of the learner node (nodes.parameters.LearnerNodeConfig, PPOConfig)
    learning_rate = 5e-4
    [restart]
    max_restarts = 3

Every field below has one default, so an empty file is a valid run. Unknown keys are refused when the file is
loaded, in the run config itself and in its `learner` and `parameters` tables (a misspelt node parameter would
otherwise leave its default in place without a word).
"""

import dataclasses
import json
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from learner.rl.config import PolicySetup, encoder_output
from msgs_py.topics import ACTIONS, EMBEDDINGS, ENV_STEP, IMAGES, METRICS, ROLLOUTS, TOKENS, sim_namespace
from nodes.parameters import ROLE_PARAMETERS, check_role_parameters

REPO = Path(__file__).resolve().parents[1]
FASTDDS_PROFILE = REPO / "deploy" / "fastdds.xml"
"""The Fast DDS profile (FASTRTPS_DEFAULT_PROFILES_FILE) precontrol's processes get unless one is named: shared
memory for large samples (see the file)."""


@dataclass
class RestartPolicy:
    max_restarts: int = 5
    """restarts of one process in a row before the supervisor gives up and stops the run (a run of stable_after_s
    or longer clears the count, so rare crashes over days do not add up)"""
    backoff_s: float = 1.0
    """delay before the first restart; doubles with each further restart"""
    max_backoff_s: float = 30.0
    """the longest delay between restarts"""
    stable_after_s: float = 60.0
    """a process that ran this long before it crashed restarts after backoff_s again, with its count cleared"""


@dataclass
class RunConfig(PolicySetup):
    """One run of the actor-learner graph. The policy's fields (learner.rl.config.PolicySetup: task, obs_kind,
    encoder, init_std, asymmetric_critic, predict_state, pooling) go to every node that needs them; `learner` and
    `parameters` are checked against the nodes' parameters (nodes.parameters) when the file is loaded."""

    name: str = ""
    """run directory name under runs_dir; "" = <UTC time>-<task>"""
    runs_dir: str = "runs"
    """where run directories go, relative to the repository root unless absolute"""
    num_sim_nodes: int = 1
    """sim node processes, each with its own actor, in namespace /sim<k>; one encoder node serves them all"""
    envs_per_sim_node: int = 8
    """vectorised envs inside one sim node"""
    image_size: int = 64
    """camera image side in pixels (pixels only); the default encoder takes 64 px (larger images are resized)"""
    seed: int = 0
    """base seed: sim node k seeds its envs from seed + 1000 k (env i of it: + i), actor k samples with seed + k,
    and the learner's PPO uses seed"""
    learner: dict[str, Any] = field(default_factory=dict)
    """ROS parameters of the learner node: fields of nodes.parameters.LearnerNodeConfig and of
    learner.rl.config.PPOConfig (total_steps, samples_per_update, learning_rate, ...)"""
    recorder: bool = True
    """start the recorder node: every topic of the run, as published, into <run>/bag (parameters.recorder:
    {"exclude": [...]} leaves topics out, {"max_file_bytes": ...} splits the files)"""
    parameters: dict[str, dict[str, Any]] = field(default_factory=dict)
    """extra ROS parameters by role ("sim", "encoder", "actor", "recorder"; nodes.parameters), over those the run
    sets"""
    finish_with: list[str] = field(default_factory=lambda: ["learner"])
    """processes (names or roles) whose clean exit (0) ends the run; [] = when every process has exited"""
    echo: list[str] = field(default_factory=lambda: ["learner"])
    """processes (names or roles) whose output the supervisor also prints (progress lines, final evaluation)"""
    graph: bool = True
    """start the actor-learner graph (sim, encoder, actor, learner, recorder); false: only `processes`"""
    processes: dict[str, list[str]] = field(default_factory=dict)
    """extra processes, name -> argv ("{python}" is this Python); a graph process of the same name is replaced"""
    domain_id: int = -1
    """ROS_DOMAIN_ID (0-101); -1 = random 1-101 per run. Multi-machine runs need the same fixed value"""
    discovery_range: str = "LOCALHOST"
    """ROS_AUTOMATIC_DISCOVERY_RANGE; LOCALHOST keeps discovery on this machine"""
    static_peers: list[str] = field(default_factory=list)
    """ROS_STATIC_PEERS: addresses of the other machines of a multi-machine run"""
    weights_key_file: str = ""
    """hex key that signs policy weights; "" = a new key in the run directory. Multi-machine: the same file"""
    run_id: str = ""
    """the id the weights' signatures are scoped to (msgs_py.weights_key.run_scoped_key); "" = the run
    directory's own (its run_id file, made at the first start and kept by restarts and resumes). Multi-machine:
    the same value everywhere; a replay that feeds a recorded run's weights to new nodes names that run's id"""
    stop_timeout_s: float = 5.0
    """on stop, how long processes get after SIGINT before SIGTERM (and as long again before SIGKILL)"""
    restart: RestartPolicy = field(default_factory=RestartPolicy)

    def __post_init__(self):
        super().__post_init__()
        if not -1 <= self.domain_id <= 101:
            raise ValueError(f"domain_id must be -1 (random) or 0-101, got {self.domain_id}")
        if self.num_sim_nodes < 0 or self.envs_per_sim_node < 1:
            raise ValueError("num_sim_nodes must be >= 0 and envs_per_sim_node >= 1")
        # What the policy sees is set once, for every node: a learner whose pooling differs from the one the
        # encoder node was started for would get chunks of the other shape and train on none of them.
        policy_fields = {f.name for f in dataclasses.fields(PolicySetup)} & set(self.learner)
        if policy_fields:
            raise ValueError(
                f"run config [learner] sets {sorted(policy_fields)}: set them at the top level, for every node"
            )
        output = self.parameters.get("encoder", {}).get("output")
        if output is not None and output != encoder_output(self.pooling):
            raise ValueError(
                f"run config [parameters.encoder] output {output!r} does not suit pooling {self.pooling!r}; "
                "leave it out: the run sets it from the pooling"
            )


def load_run_config(path: Path) -> RunConfig:
    """RunConfig from a .json or .toml file; unknown keys are an error (a typo must not pass silently)."""
    path = Path(path)
    if path.suffix == ".toml":
        data = tomllib.loads(path.read_text())
    elif path.suffix == ".json":
        data = json.loads(path.read_text())
    else:
        raise ValueError(f"run config must be .json or .toml, got {path}")
    return run_config_from_dict(data)


def run_config_from_dict(data: dict[str, Any]) -> RunConfig:
    known = {f.name for f in dataclasses.fields(RunConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown run config keys {unknown}; known: {sorted(known)}")
    restart = data.get("restart", {})
    restart_known = {f.name for f in dataclasses.fields(RestartPolicy)}
    if set(restart) - restart_known:
        raise ValueError(f"unknown restart keys {sorted(set(restart) - restart_known)}")
    check_role_parameters("learner", data.get("learner", {}), "run config [learner]")
    for role, parameters in data.get("parameters", {}).items():
        if role not in ROLE_PARAMETERS:
            raise ValueError(f"run config [parameters]: unknown role {role!r}; roles: {sorted(ROLE_PARAMETERS)}")
        check_role_parameters(role, parameters, f"run config [parameters.{role}]")
    return RunConfig(**{**data, "restart": RestartPolicy(**restart)})


def role_of(process_name: str) -> str:
    """The role of a process: its name without the trailing index (sim3 -> sim)."""
    return process_name.rstrip("0123456789") or process_name


def ros_parameter(name: str, value: Any) -> list[str]:
    # JSON is valid YAML, which is how rcl parses `-p` values: strings stay strings, lists stay lists.
    return ["-p", f"{name}:={json.dumps(value)}"]


def _node(module: str, name: str, namespace: str, parameters: dict[str, Any]) -> list[str]:
    argv = [sys.executable, "-m", f"nodes.{module}", "--ros-args", "-r", f"__node:={name}"]
    if namespace:
        argv += ["-r", f"__ns:={namespace}"]
    for key, value in parameters.items():
        argv += ros_parameter(key, value)
    return argv


def run_processes(config: RunConfig) -> dict[str, list[str]]:
    """Process name -> argv for the whole run (all machines). The node parameters are the contract with
    the role modules (DESIGN.md, "deploy/"). "{run_dir}" in an argument is the run directory (supervisor)."""
    processes = {}
    extra = config.parameters
    if config.graph:
        pixels = config.obs_kind == "pixels"
        tokens = encoder_output(config.pooling) == "tokens"
        namespaces = [sim_namespace(k) for k in range(config.num_sim_nodes)]
        for k, namespace in enumerate(namespaces):
            processes[f"sim{k}"] = _node(
                "sim_node",
                "sim",
                namespace,
                {
                    "task": config.task,
                    "num_envs": config.envs_per_sim_node,
                    "image_size": config.image_size if pixels else 0,
                    "seed": config.seed + 1000 * k,
                    "send_state": not pixels or config.asymmetric_critic,
                    **extra.get("sim", {}),
                },
            )
            processes[f"actor{k}"] = _node(
                "actor_node",
                "actor",
                namespace,
                {
                    "actor_id": f"actor{k}",
                    "obs_kind": config.obs_kind,
                    "seed": config.seed + k,
                    **extra.get("actor", {}),
                },
            )
        if pixels and namespaces:
            # One encoder for all sim nodes of this machine: it batches their images into one forward pass.
            processes["encoder"] = _node(
                "encoder_node",
                "encoder",
                "",
                {
                    "encoder": config.encoder,
                    "sim_namespaces": namespaces,
                    "output": encoder_output(config.pooling),
                    **extra.get("encoder", {}),
                },
            )
        processes["learner"] = _node(
            "learner_node",
            "learner",
            "",
            {
                "task": config.task,
                "obs_kind": config.obs_kind,
                "encoder": config.encoder,
                "init_std": config.init_std,
                "asymmetric_critic": config.asymmetric_critic,
                "predict_state": config.predict_state,
                "pooling": config.pooling,
                "image_size": config.image_size,
                "seed": config.seed,
                **config.learner,
            },
        )
        if config.recorder:
            # Typed topics are subscribed before discovery, so their first messages are kept; the recorder
            # finds the rest (weights, diagnostics, anything a user adds) by graph polling.
            ours = "precontrol_interfaces/msg/"
            topics = [f"{METRICS}:{ours}TrainingMetrics"]
            # A token run's chunks and tokens hold L x D numbers per env step (64 x 192 for the default
            # encoder): 4 and 2 times the bytes of the images. Both follow from the recorded images, env steps and
            # weights (replay re-encodes them), so such a run records them only when asked to (`exclude`).
            unrecorded = []
            if tokens:
                unrecorded.append(ROLLOUTS)
            else:
                topics.append(f"{ROLLOUTS}:{ours}RolloutChunk")
            for namespace in namespaces:
                topics += [f"{namespace}/{ENV_STEP}:{ours}EnvStep", f"{namespace}/{ACTIONS}:{ours}ActionBatch"]
                if pixels:
                    topics.append(f"{namespace}/{IMAGES}:{ours}ImageBatch")
                    if tokens:
                        unrecorded.append(f"{namespace}/{TOKENS}")
                    else:
                        topics.append(f"{namespace}/{EMBEDDINGS}:{ours}EmbeddingBatch")
            recorder = {"output_dir": "{run_dir}/bag", "all_topics": True, "topics": topics}
            if unrecorded:
                recorder["exclude"] = unrecorded
            processes["recorder"] = _node("recorder_node", "recorder", "", {**recorder, **extra.get("recorder", {})})
    for name, argv in config.processes.items():
        processes[name] = [sys.executable if arg == "{python}" else arg for arg in argv]
    return processes
