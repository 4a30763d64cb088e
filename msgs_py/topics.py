"""The actor-learner graph's topic names, without ROS, so that the supervisor and tools can name topics too.

Topic scheme: a sim node and its actor run in the sim node's namespace (`sim_namespace(k)` = /sim<k>, set with
`--ros-args -r __ns:=/sim<k>`) and use the relative names below, so any number of sim nodes coexist without
code changes (a node serving several sim nodes, as the encoder does, resolves them under each namespace);
per-env topics add `env<i>/` (`env_topic`). Graph-wide topics are absolute, under /precontrol.
The QoS each kind of topic uses is in nodes/graph.py.
"""

# Relative to the sim node's namespace.
ENV_STEP = "env_step"  # precontrol_interfaces/EnvStep, sim -> actor
IMAGES = "images"  # precontrol_interfaces/ImageBatch, sim -> encoder
EMBEDDINGS = "embeddings"  # precontrol_interfaces/EmbeddingBatch, encoder -> actor
TOKENS = "tokens"  # precontrol_interfaces/TokenBatch, encoder -> actor, for policies that pool the tokens
ACTIONS = "actions"  # precontrol_interfaces/ActionBatch, actor -> sim

# Absolute: one of each per run.
POLICY_WEIGHTS = "/precontrol/policy_weights"  # precontrol_interfaces/PolicyWeights, learner -> actors
ROLLOUTS = "/precontrol/rollouts"  # precontrol_interfaces/RolloutChunk, actors -> learner
METRICS = "/precontrol/metrics"  # precontrol_interfaces/TrainingMetrics, any -> recorder


def sim_namespace(sim_id: int) -> str:
    """The namespace of sim node `sim_id` and its actor, e.g. sim_namespace(2) -> "/sim2"."""
    return f"/sim{sim_id}"


def env_topic(env_id: int, name: str) -> str:
    """Relative per-env topic, e.g. env_topic(3, "camera/image_raw") -> "env3/camera/image_raw"."""
    return f"env{env_id}/{name}"
