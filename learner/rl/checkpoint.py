"""PPO checkpoints: tensors in `<stem>.safetensors`, configuration and counters in `<stem>.json`. No pickle.

safetensors keys: "model/<parameter name>", "optimizer/<param index>/<state name>" (Adam's step, exp_avg,
exp_avg_sq), "rng/ppo_generator" (the minibatch shuffler) and "rng/torch" (torch's global generator, which
samples actions), both as uint8 state tensors.
JSON: the format tag, the ActorCriticSpec, the PPOConfig, the PPO schedule position (iteration), Adam's
param_groups without the parameters, and a free `trainer` dict (step counter, seeds, ...) of the caller.
"""

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from learner.rl.actor_critic import ActorCritic, ActorCriticSpec
from learner.rl.config import PPOConfig
from learner.rl.ppo import PPO

FORMAT = "precontrol-ppo-checkpoint/1"


def checkpoint_paths(stem: str | Path) -> tuple[Path, Path]:
    """The (.safetensors, .json) pair of a checkpoint stem ("run/checkpoints/iter_000100")."""
    stem = Path(stem)
    if stem.suffix in (".safetensors", ".json"):
        stem = stem.with_suffix("")
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The stem of the run's highest-numbered checkpoint (run/checkpoints/iter_NNNNNN); None if it has none.

    Stems sort by number because save() names them with six digits.
    """
    stems = sorted((Path(run_dir) / "checkpoints").glob("iter_*.json"))
    return stems[-1].with_suffix("") if stems else None


def save_checkpoint(stem: str | Path, ppo: PPO, trainer_state: dict) -> None:
    """Write the checkpoint pair for `ppo`; `trainer_state` must be JSON-serialisable."""
    tensor_path, json_path = checkpoint_paths(stem)
    tensor_path.parent.mkdir(parents=True, exist_ok=True)
    optimizer_state = ppo.optimizer.state_dict()
    tensors = {f"model/{name}": value.detach().contiguous() for name, value in ppo.actor_critic.state_dict().items()}
    for param_index, param_state in optimizer_state["state"].items():
        for name, value in param_state.items():
            tensors[f"optimizer/{param_index}/{name}"] = torch.as_tensor(value).contiguous()
    tensors["rng/ppo_generator"] = ppo.generator.get_state()
    tensors["rng/torch"] = torch.get_rng_state()
    meta = {
        "format": FORMAT,
        "actor_critic": asdict(ppo.actor_critic.spec),
        "ppo_config": asdict(ppo.config),
        "ppo_iteration": ppo.iteration,
        "optimizer_param_groups": optimizer_state["param_groups"],
        "trainer": trainer_state,
    }
    json_text = json.dumps(meta, indent=2)  # fails here, before any file is written, on non-JSON trainer state
    # Write to temporaries then rename, so a crash mid-save leaves the previous checkpoint intact.
    save_file(tensors, str(tensor_path) + ".tmp")
    Path(str(json_path) + ".tmp").write_text(json_text)
    Path(str(tensor_path) + ".tmp").replace(tensor_path)
    Path(str(json_path) + ".tmp").replace(json_path)


@dataclass(frozen=True)
class RunSettings:
    """The task, encoder and seed of the run that wrote a checkpoint, and the configuration they come from."""

    task: str
    encoder: str
    """learner.vision.encoder.load_encoder source ("default", "slotmim", "random" or a path)."""
    seed: int
    config: dict
    """The one-process trainer's train_config or the graph learner node's learner_config."""


def run_settings(meta: dict) -> RunSettings:
    """RunSettings from a checkpoint's JSON side-car (either trainer's): learner.rl.train keeps all three in its
    train_config, the learner node task and encoder in its learner_config and the seed in ppo_config."""
    trainer = meta.get("trainer", {})
    if "train_config" in trainer:
        config = trainer["train_config"]
        return RunSettings(config["task"], str(config["encoder"]), config["seed"], config)
    if "learner_config" in trainer:
        config = trainer["learner_config"]
        return RunSettings(config["task"], str(config["encoder"]), meta["ppo_config"]["seed"], config)
    raise ValueError(
        "checkpoint carries neither a train_config (learner.rl.train) nor a learner_config (nodes.learner_node)"
    )


def _read_meta(json_path: Path) -> dict:
    if not json_path.is_file():
        raise FileNotFoundError(f"checkpoint config {json_path} does not exist")
    meta = json.loads(json_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{json_path} is not a {FORMAT} file (format: {meta.get('format')!r})")
    return meta


def _actor_critic(meta: dict, tensors: dict[str, torch.Tensor]) -> ActorCritic:
    fields = meta["actor_critic"]
    actor_critic = ActorCritic(ActorCriticSpec(**{**fields, "hidden_sizes": tuple(fields["hidden_sizes"])}))
    actor_critic.load_state_dict({k.removeprefix("model/"): v for k, v in tensors.items() if k.startswith("model/")})
    return actor_critic


def _read_tensors(tensor_path: Path) -> dict[str, torch.Tensor]:
    if not tensor_path.is_file():
        raise FileNotFoundError(f"checkpoint tensors {tensor_path} do not exist")
    return load_file(str(tensor_path))


def load_policy(stem: str | Path) -> ActorCritic:
    """The ActorCritic of a checkpoint, weights loaded, in eval mode (for evaluation and the policy node)."""
    tensor_path, json_path = checkpoint_paths(stem)
    return _actor_critic(_read_meta(json_path), _read_tensors(tensor_path)).eval()


def load_checkpoint(stem: str | Path) -> tuple[PPO, dict]:
    """Rebuild PPO (model, Adam state, schedule position, shuffler) and torch's global RNG from a checkpoint.

    Returns (ppo, trainer_state).
    """
    tensor_path, json_path = checkpoint_paths(stem)
    meta = _read_meta(json_path)
    tensors = _read_tensors(tensor_path)
    ppo = PPO(_actor_critic(meta, tensors), PPOConfig(**meta["ppo_config"]))
    ppo.iteration = meta["ppo_iteration"]

    optimizer_state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optimizer/"):
            _, param_index, name = key.split("/")
            optimizer_state.setdefault(int(param_index), {})[name] = value
    ppo.optimizer.load_state_dict({"state": optimizer_state, "param_groups": meta["optimizer_param_groups"]})
    ppo.generator.set_state(tensors["rng/ppo_generator"])
    torch.set_rng_state(tensors["rng/torch"])
    return ppo, meta["trainer"]
