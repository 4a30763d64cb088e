"""From the env's batched Observation to the policy's tensors, and the deterministic policy evaluation runs."""

import numpy as np
import torch

from learner.rl.actor_critic import ActorCritic
from learner.rl.config import TOKEN_POOLINGS


class PolicyObservation:
    """Turns the env's batched Observation into the policy's tensors: {"state"}, {"embedding", "proprio"}, or,
    for a policy with pooling "map" or "keypoints" (learner.rl.actor_critic.TOKEN_POOLINGS), {"tokens": the patch
    tokens (N, L, D), "proprio"}. With `with_state` a pixels observation also carries {"state"}, the oracle state
    an asymmetric critic reads."""

    def __init__(self, obs_kind: str, encoder=None, pooling: str = "embedding", with_state: bool = False):
        if obs_kind == "pixels" and encoder is None:
            raise ValueError("obs_kind 'pixels' needs an encoder")
        self.obs_kind, self.encoder, self.pooling, self.with_state = obs_kind, encoder, pooling, with_state

    def __call__(self, obs) -> dict[str, torch.Tensor]:
        if self.obs_kind == "oracle":
            return {"state": torch.as_tensor(obs.state, dtype=torch.float32)}
        pixels = self._pixels(obs)
        if self.with_state:
            pixels["state"] = torch.as_tensor(obs.state, dtype=torch.float32)
        return pixels

    def _pixels(self, obs) -> dict[str, torch.Tensor]:
        if obs.image is None:
            raise ValueError("obs_kind 'pixels' needs an env that renders images (image_size > 0)")
        proprio = torch.as_tensor(obs.proprio, dtype=torch.float32)
        if self.pooling in TOKEN_POOLINGS:
            with torch.inference_mode():
                tokens = torch.as_tensor(self.encoder.encode_tokens(obs.image)[:, 1:], dtype=torch.float32)
            return {"tokens": tokens.clone(), "proprio": proprio}  # a clone outside inference mode trains
        with torch.inference_mode():
            embedding = torch.as_tensor(self.encoder.encode(obs.image), dtype=torch.float32)
        return {"embedding": embedding.clone(), "proprio": proprio}


def deterministic_policy(actor_critic: ActorCritic, to_policy_obs: PolicyObservation):
    """Observation -> (N, A) numpy actions: the policy mean (evaluation)."""

    def policy(obs) -> np.ndarray:
        with torch.no_grad():
            return actor_critic.act_deterministic(to_policy_obs(obs)).numpy()

    return policy
