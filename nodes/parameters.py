"""Every graph node's parameters, as typed dataclasses without ROS, so that a run configuration can be checked
against them when it is loaded (deploy.config), before any process starts.

Each node declares one ROS parameter per field (nodes.base.declare_config) and refuses `-p` overrides of
parameters it does not declare (nodes.base.run_node). `ROLE_PARAMETERS` maps a role of deploy.config to the
dataclasses whose fields make its parameters.
"""

from dataclasses import dataclass, field, fields

from bag.writer import WriterConfig
from learner.rl.config import PolicySetup, PPOConfig, TrainingBudget


@dataclass
class SimNodeConfig:
    task: str = "FrankaReach"
    """sim task (sim.TASKS)"""
    num_envs: int = 8
    """envs stepped by this node"""
    image_size: int = 64
    """wrist-camera image side in pixels; 0 = no rendering (oracle runs)"""
    seed: int = 0
    """env i is seeded with seed + i"""
    num_workers: int = 1
    """sim worker processes for the envs (1: in this process, which suits one core per sim node)"""
    send_state: bool = False
    """include the oracle state in EnvStep (oracle runs ask for it)"""
    publish_views: bool = True
    """publish the per-env camera and joint-state topics (best effort: nobody listening costs little)"""
    step_timeout_s: float = 5.0
    """how long to wait for a step's actions before counting a timeout and publishing the step again"""
    diagnostics_period_s: float = 5.0
    """how often counters and latencies are published and written"""


@dataclass
class EncoderNodeConfig:
    encoder: str = "default"
    """"default" (the shipped MAE encoder), "slotmim" (the shipped SlotMIM), "random", or a checkpoint path
    (learner.vision.encoder.load_encoder)"""
    sim_namespaces: list[str] = field(default_factory=list)
    """sim namespaces to serve; [] = this node's own namespace (relative topics)"""
    output: str = "embeddings"
    """"embeddings" (EmbeddingBatch on <ns>/embeddings: the pooled embedding MVP's policy reads) or "tokens"
    (TokenBatch on <ns>/tokens: the patch tokens in half precision, for a policy that pools them itself; always
    the eager torch ViT)"""
    max_batch: int = 64
    """images that make a full batch"""
    max_wait_s: float = 0.005
    """longest wait for a fuller batch after the oldest pending image batch arrived"""
    precision: str = "auto"
    """"auto" (bf16 where the CPU computes it natively), "fp32" or "bf16" """
    runtime: str = "torch"
    """one of learner.vision.encoder.RUNTIMES: "torch", or "torch-compile" (inductor; compiles one graph per
    power-of-two batch size at start-up, which takes seconds each, and pays off for large encoders); the
    onnxruntime ones suit single frames, not batches"""
    torch_threads: int = 1
    """torch threads of the forward pass"""
    diagnostics_period_s: float = 5.0
    """how often counters and throughput are published and written"""


@dataclass
class ActorNodeConfig:
    actor_id: str = "actor0"
    """name in the chunks it sends (the learner measures lag per actor)"""
    obs_kind: str = "pixels"
    """"pixels" (embedding + proprio) or "oracle" (EnvStep state)"""
    horizon: int = 32
    """steps per rollout chunk (MVP: 32)"""
    chunks_per_version: int = 0
    """chunks sent under one policy version before the actor waits for a newer one. 1, with the learner's
    samples_per_update = actors x envs x horizon, is synchronous PPO as MVP runs it (policy lag 0); 0 = never
    wait (asynchronous: the sims never idle during updates, chunks lag 1-2 versions)"""
    seed: int = 0
    """seed of action sampling"""
    deterministic: bool = False
    """act with the policy mean instead of sampling (evaluation runs, and runs whose replay must reproduce
    the recorded actions bit for bit); chunks still go to the learner"""
    torch_threads: int = 1
    """torch threads for the policy (a small MLP: one is plenty)"""
    diagnostics_period_s: float = 5.0
    """how often counters and latencies are published and written"""


@dataclass
class LearnerNodeConfig(TrainingBudget, PolicySetup):
    """The learner node's own parameters; it declares PPOConfig's fields as parameters too. The shared fields come
    from learner.rl.config."""

    image_size: int = 64
    """camera image side of the evaluation envs (pixels): the sim nodes' image_size"""
    samples_per_update: int = 8192
    """accepted samples that make one PPO batch (MVP: 256 envs x 32 steps)"""
    max_policy_lag: int = 2
    """chunks whose policy version is more than this many versions behind the learner's are dropped"""
    eval_workers: int = 1
    """sim processes of the final evaluation"""
    torch_threads: int = 1
    """torch threads of the update (the sim nodes take the other cores)"""
    run_dir: str = ""
    """where metrics, checkpoints and the evaluation go; "" = $PRECONTROL_RUN_DIR, else runs/<time>-learner"""
    resume: str = "auto"
    """checkpoint stem to resume from; "auto" = the newest in <run_dir>/checkpoints if any; "" = never"""
    diagnostics_period_s: float = 5.0
    """how often counters are published and written, besides at every update"""


@dataclass
class RecorderNodeConfig:
    output_dir: str = "bag"
    """The bag directory to create; files are <dir name>_<i>.mcap. If it exists and is not empty (a restarted
    recorder), the bag goes to <output_dir>_<k> with the first free k, so earlier recordings stay intact."""
    topics: list[str] = field(default_factory=list)
    """Topics to subscribe up front, each '/name' or '/name:pkg/msg/Type' (quote the list on the command line)."""
    all_topics: bool = True
    """Also record every other topic graph polling discovers (hidden '_' topics excluded)."""
    exclude: list[str] = field(default_factory=list)
    """Topics never recorded (wins over `topics`)."""
    exclude_regex: str = ""
    """Topics never recorded if this Python regular expression matches anywhere in the name (rosbag2's
    --exclude-regex; wins over `topics`); "": none. E.g. "/camera/image_raw$" for the per-env camera views."""
    poll_period_s: float = 0.2
    """How often the graph is polled for new topics and changed publishers."""
    depth: int = 100
    """Keep-last depth of every subscription: how many messages may queue before the recorder drops."""
    chunk_size: int = 4 << 20
    """See WriterConfig.chunk_size. Larger than the writer's default because every closed chunk adds an entry (a few
    KB with tens of topics) to the file's chunk index, which stays in memory until the file closes; a chunk still
    closes after `max_chunk_age_s`, so a SIGKILL loses no more time than with small chunks."""
    max_chunk_age_s: float = WriterConfig.max_chunk_age_s
    """See WriterConfig.max_chunk_age_s."""
    max_file_bytes: int = 1 << 30
    """See WriterConfig.max_file_bytes; 0: no split by size."""
    max_file_duration_s: float = 600.0
    """See WriterConfig.max_file_duration_s; 0: no split by duration. Together with the size split this bounds the
    recorder's memory: a file holds at most max_file_duration_s / max_chunk_age_s chunks closed by age plus
    max_file_bytes x compression ratio / chunk_size closed by size, and its index is freed when it closes. A size
    split alone does not bound it, since slow topics fill a file in days of one-second chunks."""
    progress_period_s: float = 5.0
    """How often a progress line (messages, MB) is logged; 0: never."""


ROLE_PARAMETERS: dict[str, tuple[type, ...]] = {
    "sim": (SimNodeConfig,),
    "encoder": (EncoderNodeConfig,),
    "actor": (ActorNodeConfig,),
    "learner": (LearnerNodeConfig, PPOConfig),
    "recorder": (RecorderNodeConfig,),
}
"""The dataclasses whose fields are each role's ROS parameters."""


def role_parameter_names(role: str) -> set[str]:
    """The ROS parameters a node of `role` declares; KeyError naming the roles for an unknown one."""
    if role not in ROLE_PARAMETERS:
        raise KeyError(f"unknown role {role!r}; roles: {sorted(ROLE_PARAMETERS)}")
    return {f.name for config_type in ROLE_PARAMETERS[role] for f in fields(config_type)}


def check_role_parameters(role: str, parameters: dict, where: str) -> None:
    """ValueError naming each key of `parameters` that a `role` node does not declare, and the ones it does."""
    declared = role_parameter_names(role)
    unknown = sorted(set(parameters) - declared)
    if unknown:
        raise ValueError(f"{where}: unknown {role} parameter(s) {unknown}; the {role} node declares {sorted(declared)}")
