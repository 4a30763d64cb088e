"""MVP's actor-critic: separate actor and critic MLPs over a shared input encoding, Gaussian policy.

Two observation kinds:
- "oracle": the policy sees the state vector, `obs["state"]` (N, S).
- "pixels": the policy sees a frozen encoder's embedding `obs["embedding"]` (N, D) and the proprioception
  `obs["proprio"]` (N, P). The embedding goes through a trainable LayerNorm (a copy of the encoder's final
  norm) and Linear(D -> 128); the proprio through Linear(P -> 128); the two are concatenated (256).
  With pooling "map" the policy sees the encoder's patch tokens `obs["tokens"]` (N, L, D) instead: each goes
  through the LayerNorm, and attentive pooling (one learned query, learner.vision.pooling.AttentivePooling),
  trained with the policy, makes the embedding that Linear(D -> 128) reads. A fixed CLS or mean keeps where in
  the image things are only faintly; a learned query can pick out the tokens that matter to the task.
  With pooling "keypoints" the LayerNorm'd tokens' mean and the image coordinates of K learned keypoints
  (learner.vision.pooling.SpatialSoftArgmax) are concatenated, D + 2K, for Linear(D + 2K -> 128): the embedding
  the encoder would publish, and where in the image the things the policy needs are (the Reach goal is a few
  pixels; a linear readout of single patch tokens finds its patch, a linear probe of the mean does not place it).

With a positive critic_state_dim the critic sees the oracle state `obs["state"]` (N, S) instead of the shared
encoding (the asymmetric actor-critic of Pinto et al. 2018): the simulator's privileged state, used in training
only. The value function then knows where the goal is even when the embedding holds it faintly, so the advantages
that train the actor are less noisy; the actor, which is all a deployed policy runs, still sees pixels only.

With state_decoder as well, a linear decoder reads the oracle state back from the actor's input encoding, and PPO
adds its squared error to the loss (PPOConfig.state_prediction_coef): an auxiliary task with privileged targets,
so that the trainable image head (the norm, the projection, the keypoints) learns where the goal is by
supervised regression on every sample, not only from the policy gradient. It is not used when acting.

The encoder itself is not part of this module: rollout storage keeps embeddings, so the PPO update never runs
the ViT.
"""

import itertools
import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.distributions import Normal

from learner.rl.config import POOLINGS, TOKEN_POOLINGS
from learner.vision.pooling import AttentivePooling, SpatialSoftArgmax

OBS_KINDS = ("oracle", "pixels")
PIXEL_PROJECTION_DIM = 128
"""Width of each of the embedding and proprio projections in the pixel input (MVP: 128 + 128)."""


@dataclass(frozen=True)
class ActorCriticSpec:
    """Everything needed to rebuild an ActorCritic (it is stored in checkpoints as JSON)."""

    obs_kind: str
    """"oracle" (state vector) or "pixels" (embedding + proprio)."""
    action_dim: int
    """Number of action dimensions A."""
    state_dim: int = 0
    """Oracle state size S (obs_kind "oracle" only)."""
    embed_dim: int = 0
    """Encoder embedding size D (obs_kind "pixels" only)."""
    proprio_dim: int = 0
    """Proprioception size P (obs_kind "pixels" only)."""
    hidden_sizes: tuple[int, ...] = (256, 128, 64)
    """Hidden layer widths of both the actor and the critic MLP (MVP: [256, 128, 64])."""
    init_std: float = 1.0
    """Initial standard deviation of the state-independent Gaussian policy (MVP: 1.0)."""
    pooling: str = "embedding"
    """Pixels only, of POOLINGS: "embedding" (MVP's), "map" (attentive pooling over the patch tokens) or
    "keypoints" (their mean and K keypoints' image coordinates)."""
    num_tokens: int = 0
    """Patch tokens L per image (TOKEN_POOLINGS only)."""
    map_heads: int = 4
    """Attention heads of the "map" pooling (D must be a multiple)."""
    num_keypoints: int = 16
    """Keypoints K of the "keypoints" pooling (robomimic's SpatialSoftmax: 32 over a ResNet's feature map)."""
    critic_state_dim: int = 0
    """Pixels only: when positive, the critic reads the oracle state of this size instead of the actor's input
    (asymmetric actor-critic); 0: MVP's critic over the same input as the actor."""
    state_decoder: bool = False
    """With critic_state_dim: a linear decoder from the actor's input encoding to the oracle state, trained as an
    auxiliary loss (PPOConfig.state_prediction_coef); off: none (MVP)."""

    def __post_init__(self):
        if self.obs_kind not in OBS_KINDS:
            raise ValueError(f"obs_kind must be one of {OBS_KINDS}, got {self.obs_kind!r}")
        if self.action_dim <= 0:
            raise ValueError(f"action_dim must be positive, got {self.action_dim}")
        if self.obs_kind == "oracle" and self.state_dim <= 0:
            raise ValueError(f"obs_kind 'oracle' needs a positive state_dim, got {self.state_dim}")
        if self.obs_kind == "pixels" and (self.embed_dim <= 0 or self.proprio_dim <= 0):
            raise ValueError(
                f"obs_kind 'pixels' needs positive embed_dim and proprio_dim, got {self.embed_dim}, {self.proprio_dim}"
            )
        if self.init_std <= 0:
            raise ValueError(f"init_std must be positive, got {self.init_std}")
        if self.pooling not in POOLINGS:
            raise ValueError(f"pooling must be one of {POOLINGS}, got {self.pooling!r}")
        if self.pooling in TOKEN_POOLINGS and (self.obs_kind != "pixels" or self.num_tokens <= 0):
            raise ValueError(
                f"pooling {self.pooling!r} needs obs_kind 'pixels' and a positive num_tokens, got {self.obs_kind!r}, "
                f"{self.num_tokens}"
            )
        if self.critic_state_dim < 0 or (self.critic_state_dim and self.obs_kind != "pixels"):
            raise ValueError(
                f"critic_state_dim must be 0, or positive with obs_kind 'pixels', got {self.critic_state_dim} "
                f"with {self.obs_kind!r}"
            )
        if self.state_decoder and not self.critic_state_dim:
            raise ValueError("state_decoder needs a positive critic_state_dim (the oracle state it predicts)")

    @property
    def actor_obs_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shape of each tensor the actor reads, by key: what a deployed policy needs."""
        if self.obs_kind == "oracle":
            return {"state": (self.state_dim,)}
        if self.pooling in TOKEN_POOLINGS:
            return {"tokens": (self.num_tokens, self.embed_dim), "proprio": (self.proprio_dim,)}
        return {"embedding": (self.embed_dim,), "proprio": (self.proprio_dim,)}

    @property
    def obs_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shape of each observation tensor that training stores, by key: the actor's, and the
        oracle state of an asymmetric critic."""
        if self.critic_state_dim:
            return {**self.actor_obs_shapes, "state": (self.critic_state_dim,)}
        return self.actor_obs_shapes


def pixels_spec(action_dim: int, proprio_dim: int, encoder, pooling: str = "embedding", **fields) -> ActorCriticSpec:
    """The spec of a pixels policy over `encoder` (a learner.vision.encoder.FrozenEncoder: its width D, and its
    patch count L for a token pooling); fields: the spec's other fields."""
    num_tokens = encoder.config.num_patches if pooling in TOKEN_POOLINGS else 0
    return ActorCriticSpec(
        "pixels",
        action_dim,
        embed_dim=encoder.embed_dim,
        proprio_dim=proprio_dim,
        pooling=pooling,
        num_tokens=num_tokens,
        **fields,
    )


def _mlp(input_dim: int, hidden_sizes: tuple[int, ...], output_dim: int, head_gain: float) -> nn.Sequential:
    """SELU MLP with orthogonal init: gain sqrt(2) on hidden layers, `head_gain` on the output layer."""
    sizes = (input_dim, *hidden_sizes)
    layers: list[nn.Module] = []
    for size_in, size_out in itertools.pairwise(sizes):
        layers += [nn.Linear(size_in, size_out), nn.SELU()]
    layers.append(nn.Linear(sizes[-1], output_dim))
    linears = [m for m in layers if isinstance(m, nn.Linear)]
    for i, linear in enumerate(linears):
        nn.init.orthogonal_(linear.weight, gain=head_gain if i == len(linears) - 1 else math.sqrt(2))
        nn.init.zeros_(linear.bias)
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """Gaussian policy pi(a | o) with mean actor(o) and learnable log-std; value V(o) = critic(o).

    Policy observations are dicts of float32 tensors keyed as in `spec.obs_shapes`, each batched (N, ...).
    Actions are unbounded samples; the environment side clips them to [-1, 1].
    """

    def __init__(self, spec: ActorCriticSpec):
        super().__init__()
        self.spec = spec
        if spec.obs_kind == "pixels":
            self.embedding_norm = nn.LayerNorm(spec.embed_dim)
            self.token_pooling = AttentivePooling(spec.embed_dim, spec.map_heads) if spec.pooling == "map" else None
            self.keypoints = (
                SpatialSoftArgmax(spec.embed_dim, spec.num_keypoints, spec.num_tokens)
                if spec.pooling == "keypoints"
                else None
            )
            image_dim = spec.embed_dim + (2 * spec.num_keypoints if self.keypoints is not None else 0)
            self.embedding_projection = nn.Linear(image_dim, PIXEL_PROJECTION_DIM)
            self.proprio_projection = nn.Linear(spec.proprio_dim, PIXEL_PROJECTION_DIM)
            input_dim = 2 * PIXEL_PROJECTION_DIM
        else:
            input_dim = spec.state_dim
        self.actor = _mlp(input_dim, spec.hidden_sizes, spec.action_dim, head_gain=0.01)
        self.critic = _mlp(spec.critic_state_dim or input_dim, spec.hidden_sizes, 1, head_gain=1.0)
        self.state_decoder = nn.Linear(input_dim, spec.critic_state_dim) if spec.state_decoder else None
        self.log_std = nn.Parameter(torch.full((spec.action_dim,), math.log(spec.init_std)))

    def load_final_norm(self, state: dict[str, torch.Tensor]) -> None:
        """Initialise the trainable embedding LayerNorm from the encoder's final norm ({"weight", "bias"}: (D,))."""
        if self.spec.obs_kind != "pixels":
            raise ValueError("load_final_norm applies to obs_kind 'pixels' only")
        self.embedding_norm.load_state_dict({"weight": state["weight"], "bias": state["bias"]})

    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Shared input encoding: obs tensors (N, ...) -> (N, F), F = S (oracle) or 256 (pixels)."""
        self._require(obs, self.spec.actor_obs_shapes)
        if self.spec.obs_kind == "oracle":
            return obs["state"]
        return torch.cat([self.image_features(obs), self.proprio_projection(obs["proprio"])], dim=-1)

    def image_features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The image half of a pixels policy's input encoding: obs["embedding"] (N, D) or obs["tokens"] (N, L, D)
        -> (N, 128), normed, pooled (token poolings) and projected. A robot computes it once per camera frame."""
        if self.token_pooling is not None:
            return self.embedding_projection(self.token_pooling(self.embedding_norm(obs["tokens"])))
        if self.keypoints is not None:
            tokens = self.embedding_norm(obs["tokens"])
            return self.embedding_projection(torch.cat([tokens.mean(dim=1), self.keypoints(tokens)], dim=-1))
        return self.embedding_projection(self.embedding_norm(obs["embedding"]))

    def act_on_image_features(self, image_features: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """The policy mean from image_features() (N, 128) and the proprio (N, P): (N, A)."""
        return self.actor(torch.cat([image_features, self.proprio_projection(proprio)], dim=-1))

    def _require(self, obs: dict[str, torch.Tensor], shapes: dict[str, tuple[int, ...]]) -> None:
        missing = [key for key in shapes if key not in obs]
        if missing:
            raise KeyError(
                f"policy observation lacks {missing} (obs_kind {self.spec.obs_kind!r} needs {list(shapes)}, got "
                f"{list(obs)})"
            )

    def _critic(self, obs: dict[str, torch.Tensor], features: torch.Tensor) -> torch.Tensor:
        """V(o): (N,), from the oracle state (asymmetric) or the shared features (N, F)."""
        if self.spec.critic_state_dim:
            self._require(obs, self.spec.obs_shapes)
            return self.critic(obs["state"]).squeeze(-1)
        return self.critic(features).squeeze(-1)

    def distribution(self, features: torch.Tensor) -> Normal:
        """Action distribution for features (N, F): Normal with mean (N, A) and std (A,) broadcast."""
        return Normal(self.actor(features), self.log_std.exp().expand(features.shape[0], -1))

    def value(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """State value V(o): (N,)."""
        return self._critic(obs, self.features(obs))

    def act(
        self, obs: dict[str, torch.Tensor], deterministic: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Actions for rollouts, sampled (or the mean if deterministic): (actions (N, A), log_probs (N,),
        values (N,))."""
        features = self.features(obs)
        dist = self.distribution(features)
        actions = dist.mean if deterministic else dist.sample()
        return actions, dist.log_prob(actions).sum(-1), self._critic(obs, features)

    def act_deterministic(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The policy mean, for evaluation: (N, A)."""
        return self.actor(self.features(obs))

    def evaluate_actions(
        self, obs: dict[str, torch.Tensor], actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """For the PPO update, given actions (N, A): (log_probs (N,), entropy (N,), values (N,))."""
        return self.evaluate_features(obs, self.features(obs), actions)

    def evaluate_features(
        self, obs: dict[str, torch.Tensor], features: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """evaluate_actions with the features (N, F) of `obs` computed already (the update also decodes them)."""
        dist = self.distribution(features)
        return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), self._critic(obs, features)
