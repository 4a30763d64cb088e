"""The actor-learner graph's shared names: topics and the QoS each kind of topic uses.

Topic scheme (DESIGN.md, "nodes/"): a sim node and its actor run in the sim node's namespace
(`sim_namespace(k)` = /sim<k>, set with `--ros-args -r __ns:=/sim<k>`) and use the relative names below, so
any number of sim nodes coexist without code changes (a node serving several sim nodes, as the encoder does,
resolves them under each namespace); per-env topics add `env<i>/`.
Graph-wide topics are absolute, under /precontrol.
"""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

# Relative to the sim node's namespace.
ENV_STEP = "env_step"          # precontrol_interfaces/EnvStep, sim -> actor
IMAGES = "images"              # precontrol_interfaces/ImageBatch, sim -> encoder
EMBEDDINGS = "embeddings"      # precontrol_interfaces/EmbeddingBatch, encoder -> actor
ACTIONS = "actions"            # precontrol_interfaces/ActionBatch, actor -> sim

# Absolute: one of each per run.
POLICY_WEIGHTS = "/precontrol/policy_weights"   # precontrol_interfaces/PolicyWeights, learner -> actors
ROLLOUTS = "/precontrol/rollouts"               # precontrol_interfaces/RolloutChunk, actors -> learner
METRICS = "/precontrol/metrics"                 # precontrol_interfaces/TrainingMetrics, any -> recorder

# Every step of the RL loop must arrive (a lost EnvStep or ActionBatch stalls a lock-step sim), so the loop
# is reliable; keep-last bounds memory if a reader falls behind.
STEP_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10,
                      durability=DurabilityPolicy.VOLATILE)
# Rollouts are the learner's data: reliable, with room for a few chunks per actor while the learner updates.
ROLLOUT_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=16,
                         durability=DurabilityPolicy.VOLATILE)
# Only the newest policy matters, and an actor that starts (or restarts) late must still get it.
# Subscribers must use this profile too: a volatile reader of a transient_local writer gets no history.
WEIGHTS_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=1,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
METRICS_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=100,
                         durability=DurabilityPolicy.VOLATILE)
# Per-env camera and joint topics are for people and tools (viewers, recorders), not for the RL loop:
# the camera convention, best effort keep-last 5, so a slow viewer never slows the sim.
VIEW_QOS = qos_profile_sensor_data


def sim_namespace(sim_id: int) -> str:
    return f"/sim{sim_id}"


def env_topic(env_id: int, name: str) -> str:
    """Relative per-env topic, e.g. env_topic(3, "camera/image_raw") -> "env3/camera/image_raw"."""
    return f"env{env_id}/{name}"
