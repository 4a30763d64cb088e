"""The settings every way of training shares, in one place: what is learned (`PolicySetup`), how long and how it
is checked (`TrainingBudget`), and PPO's hyper-parameters (`PPOConfig`). The in-process trainer
(learner.rl.train.TrainConfig), the learner node (nodes.parameters.LearnerNodeConfig) and a run configuration
(deploy.config.RunConfig) build on these, so a field means the same and has the same default everywhere.

No torch and no ROS here: the supervisor checks run configurations against these classes when it loads them.
"""

from dataclasses import dataclass

OBS_KINDS = ("pixels", "oracle")
POOLINGS = ("embedding", "map", "keypoints")
"""How a pixels policy gets its image vector: the encoder's own pooled "embedding", or "map" or "keypoints" over
its patch tokens (learner.rl.actor_critic)."""
TOKEN_POOLINGS = ("map", "keypoints")
"""The poolings whose policy observation is the patch tokens rather than the pooled embedding."""
ENCODER_OUTPUTS = ("embeddings", "tokens")
"""What the graph's encoder node publishes (nodes.parameters.EncoderNodeConfig.output)."""


def encoder_output(pooling: str) -> str:
    """The encoder node output (ENCODER_OUTPUTS) a policy of `pooling` reads: the patch tokens for a token
    pooling, else the pooled embeddings."""
    return "tokens" if pooling in TOKEN_POOLINGS else "embeddings"


LR_SCHEDULES = ("cosine", "constant")


def _next_post_init(config, cls: type) -> None:
    """Run the __post_init__ after `cls`'s in `config`'s MRO, so that a config built on several of these classes
    validates the fields of each."""
    following = getattr(super(cls, config), "__post_init__", None)
    if following is not None:
        following()


@dataclass
class PolicySetup:
    """What the policy is trained on and what it sees."""

    task: str = "FrankaReach"
    """Task name (sim.TASKS)."""
    obs_kind: str = "pixels"
    """"pixels" (wrist camera -> frozen encoder embedding, plus proprio) or "oracle" (the state vector)."""
    encoder: str = "default"
    """Frozen encoder for obs_kind "pixels": "default" (the shipped MAE), "slotmim", "random", or a checkpoint path
    (learner.vision.encoder.load_encoder)."""
    init_std: float = 1.0
    """Initial standard deviation of the Gaussian policy's actions, which lie in [-1, 1] (MVP: 1.0)."""
    asymmetric_critic: bool = False
    """Pixels only: the critic sees the simulator's oracle state while the actor sees pixels (training-only
    privileged information, Pinto et al. 2018; learner.rl.actor_critic). Off: MVP's critic over the actor's
    input."""
    predict_state: bool = False
    """With asymmetric_critic: the actor's input encoding also predicts the oracle state, an auxiliary loss
    (learner.rl.actor_critic, PPOConfig.state_prediction_coef) that trains the image head by regression. Off:
    none (MVP)."""
    pooling: str = "embedding"
    """How the pixels policy pools the frozen encoder's output (POOLINGS): "embedding" (MVP's: the encoder's own
    CLS or patch mean), "map" (attentive pooling over the patch tokens, trained with the policy) or "keypoints"
    (the tokens' mean and learned keypoints' image coordinates). In the graph, "map" and "keypoints" make the
    encoder node publish the patch tokens (TokenBatch) instead of the pooled embedding."""

    def __post_init__(self):
        _next_post_init(self, PolicySetup)
        if self.predict_state and not self.asymmetric_critic:
            raise ValueError("predict_state needs asymmetric_critic (the oracle state comes with the critic's input)")
        if self.asymmetric_critic and self.obs_kind != "pixels":
            raise ValueError("asymmetric_critic needs obs_kind 'pixels' (an oracle policy's critic sees the state)")
        if self.obs_kind not in OBS_KINDS:
            raise ValueError(f"obs_kind must be one of {OBS_KINDS}, got {self.obs_kind!r}")
        if self.init_std <= 0:
            raise ValueError(f"init_std must be positive, got {self.init_std}")
        if self.pooling not in POOLINGS:
            raise ValueError(f"pooling must be one of {POOLINGS}, got {self.pooling!r}")
        if self.pooling in TOKEN_POOLINGS and self.obs_kind != "pixels":
            raise ValueError(f"pooling {self.pooling!r} needs obs_kind 'pixels' (it pools the encoder's patch tokens)")


@dataclass
class TrainingBudget:
    """How long training runs, how often it is saved, and how the final policy is evaluated."""

    total_steps: int = 1_000_000
    """Env-step budget: environment steps whose samples go into PPO updates."""
    checkpoint_every: int = 25
    """PPO updates between checkpoints (the last update is always saved)."""
    eval_episodes: int = 50
    """Episodes of each deterministic evaluation (the final one, and periodic ones where a trainer runs them)."""
    eval_envs: int = 10
    """Environments of the evaluation env."""

    def __post_init__(self):
        _next_post_init(self, TrainingBudget)
        for name in ("total_steps", "checkpoint_every", "eval_envs"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.eval_episodes < 0:
            raise ValueError(f"eval_episodes must be >= 0, got {self.eval_episodes}")


@dataclass
class PPOConfig:
    """PPO hyper-parameters; defaults are MVP's for the Franka tasks (PIXMC.md, "PPO defaults")."""

    learning_rate: float = 1e-3
    """Adam step size at the start of the schedule (MVP: 1e-3 Franka, 5e-4 Kuka)."""
    lr_schedule: str = "cosine"
    """"cosine": decay from learning_rate to 0 over num_iterations updates (MVP); "constant"."""
    num_iterations: int = 500
    """Length of the learning-rate schedule in updates (MVP Reach: 500)."""
    num_epochs: int = 10
    """Passes over each batch."""
    num_minibatches: int = 4
    """Minibatches per epoch; the batch is split evenly (remainder samples are dropped)."""
    clip_coef: float = 0.1
    """Surrogate clipping range epsilon."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    value_coef: float = 2.0
    """Weight of the (unclipped) squared-error value loss."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before GAE (MVP: 1). Dense rewards of about 1 a step give discounted returns
    near 100, whose value loss dominates the gradient that max_grad_norm clips; a smaller scale is a fixed
    stand-in for return normalisation. Episode returns are reported unscaled."""
    state_prediction_coef: float = 1.0
    """Weight of the auxiliary state-prediction loss of a policy with a state decoder (ActorCriticSpec.
    state_decoder): the mean squared error of the oracle state, standardised over each batch; no effect without
    one."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip."""
    normalize_advantages: bool = True
    """Normalise advantages to zero mean, unit std over each whole batch (as MVP does)."""
    bootstrap_on_timeout: bool = False
    """Bootstrap the value at episode-length truncations instead of treating them as terminal (MVP: terminal)."""
    seed: int = 0
    """Seed of the generator that shuffles minibatches."""

    def __post_init__(self):
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        for name in ("learning_rate", "num_iterations", "num_epochs", "num_minibatches", "clip_coef", "reward_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"PPOConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"gamma and gae_lambda must lie in [0, 1], got {self.gamma}, {self.gae_lambda}")
