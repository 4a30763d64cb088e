"""PPO's update (clipped surrogate, unclipped value loss), configured as MVP configures it.

`PPO.update(batch)` takes a Batch assembled anywhere (learner/rl/rollout.py) and runs one iteration: the
learning-rate schedule step, advantage normalisation, then epochs of shuffled minibatches. It reads top to
bottom like CleanRL's ppo_continuous_action.py.
"""

import math

import torch
from torch import nn

from learner.rl.actor_critic import ActorCritic
from learner.rl.config import PPOConfig
from learner.rl.rollout import Batch


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var(target - predicted) / Var(target) over (B,) tensors; nan when the target is constant."""
    target_variance = target.var()
    if target_variance == 0:
        return float("nan")
    return float(1.0 - (target - predicted).var() / target_variance)


class PPO:
    """The optimiser side of PPO: an ActorCritic, its Adam optimiser and the schedule position."""

    def __init__(self, actor_critic: ActorCritic, config: PPOConfig):
        self.actor_critic = actor_critic
        self.config = config
        # fused: one kernel for all parameters instead of a Python loop over them, a real share of a CPU update.
        self.optimizer = torch.optim.Adam(actor_critic.parameters(), lr=config.learning_rate, fused=True)
        self.iteration = 0
        """Updates done so far: the learning-rate schedule position."""
        self.generator = torch.Generator().manual_seed(config.seed)

    def learning_rate(self) -> float:
        """The step size of the next update."""
        if self.config.lr_schedule == "constant":
            return self.config.learning_rate
        progress = min(self.iteration / self.config.num_iterations, 1.0)
        return self.config.learning_rate * 0.5 * (1.0 + math.cos(math.pi * progress))

    def update(self, batch: Batch) -> dict[str, float]:
        """One PPO iteration on `batch` (B samples); returns the iteration's metrics."""
        cfg = self.config
        learning_rate = self.learning_rate()
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate

        advantages = batch.advantages
        if cfg.normalize_advantages:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

        batch_size = len(batch)
        minibatch_size = batch_size // cfg.num_minibatches
        if minibatch_size == 0:
            raise ValueError(f"batch of {batch_size} samples is too small for {cfg.num_minibatches} minibatches")
        decoder = self.actor_critic.state_decoder
        if decoder is not None:  # standardised, so that every state dimension counts alike
            state = batch.obs["state"]
            state_target = (state - state.mean(0)) / (state.std(0) + 1e-6)
        clip_fractions, approx_kls, state_losses = [], [], []
        for _epoch in range(cfg.num_epochs):
            order = torch.randperm(batch_size, generator=self.generator)
            for start in range(0, minibatch_size * cfg.num_minibatches, minibatch_size):
                idx = order[start : start + minibatch_size]
                # index_select: half the time of advanced indexing for the (B, L, D) patch tokens of "map"
                mb_obs = {key: tensor.index_select(0, idx) for key, tensor in batch.obs.items()}
                features = self.actor_critic.features(mb_obs)
                new_log_probs, entropy, new_values = self.actor_critic.evaluate_features(
                    mb_obs, features, batch.actions[idx]
                )
                log_ratio = new_log_probs - batch.log_probs[idx]
                ratio = log_ratio.exp()
                with torch.no_grad():
                    # http://joschu.net/blog/kl-approx.html
                    approx_kls.append(((ratio - 1) - log_ratio).mean().item())
                    clip_fractions.append(((ratio - 1.0).abs() > cfg.clip_coef).float().mean().item())

                mb_advantages = advantages[idx]
                policy_loss = torch.max(
                    -mb_advantages * ratio, -mb_advantages * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)
                ).mean()
                value_loss = (new_values - batch.returns[idx]).pow(2).mean()
                entropy_loss = entropy.mean()
                loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy_loss
                if decoder is not None:
                    state_loss = (decoder(features) - state_target[idx]).pow(2).mean()
                    state_losses.append(state_loss.item())
                    loss = loss + cfg.state_prediction_coef * state_loss

                self.optimizer.zero_grad()
                loss.backward()
                grad_norm = nn.utils.clip_grad_norm_(self.actor_critic.parameters(), cfg.max_grad_norm)
                self.optimizer.step()

        self.iteration += 1
        state_prediction = {"losses/state_prediction": sum(state_losses) / len(state_losses)} if state_losses else {}
        return {
            **state_prediction,
            "charts/learning_rate": learning_rate,
            "charts/action_std": self.actor_critic.log_std.exp().mean().item(),
            "losses/policy_loss": policy_loss.item(),
            "losses/value_loss": value_loss.item(),
            "losses/entropy": entropy_loss.item(),
            "losses/approx_kl": sum(approx_kls) / len(approx_kls),
            "losses/clip_fraction": sum(clip_fractions) / len(clip_fractions),
            "losses/grad_norm": grad_norm.item(),
            "losses/explained_variance": explained_variance(batch.values, batch.returns),
        }
