"""Run configurations and node parameters: a misspelt key is refused, by the run config loader and by the nodes."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest

from deploy.config import REPO, RunConfig, load_run_config, role_of, run_config_from_dict, run_processes
from learner.rl.config import PolicySetup, TrainingBudget
from learner.rl.train import TrainConfig
from nodes.parameters import LearnerNodeConfig, role_parameter_names

SHIPPED_CONFIGS = sorted((REPO / "deploy" / "configs").glob("*.json"))


def ros_parameters(argv: list[str]) -> dict[str, str]:
    """The `-p name:=value` pairs of a node's argv."""
    return dict(argv[i + 1].split(":=", 1) for i, arg in enumerate(argv) if arg == "-p")


@pytest.mark.parametrize("path", SHIPPED_CONFIGS, ids=lambda p: p.name)
def test_every_parameter_the_run_passes_is_declared_by_its_node(path):
    processes = run_processes(load_run_config(path))
    assert {"learner", "sim0", "actor0", "recorder"} <= set(processes)
    for name, argv in processes.items():
        passed = set(ros_parameters(argv))
        assert passed, name
        assert passed <= role_parameter_names(role_of(name)), (name, passed - role_parameter_names(role_of(name)))


@pytest.mark.parametrize(
    ("data", "named"),
    [
        ({"learner": {"total_stepz": 1000}}, "total_stepz"),
        ({"parameters": {"sim": {"num_envz": 16}}}, "num_envz"),
        ({"parameters": {"actor": {"horizon": 8, "chunks_per_versoin": 1}}}, "chunks_per_versoin"),
        ({"parameters": {"simulator": {"num_envs": 16}}}, "simulator"),
        ({"envs_per_simnode": 4}, "envs_per_simnode"),
    ],
)
def test_a_misspelt_key_is_refused_at_load_naming_it(data, named):
    with pytest.raises(ValueError, match=named) as error:
        run_config_from_dict(data)
    # The message lists the valid keys, so the user sees what was meant.
    assert any(valid in str(error.value) for valid in ("total_steps", "num_envs", "chunks_per_version", "sim"))


def test_the_learner_table_takes_ppo_and_learner_fields():
    config = run_config_from_dict({"learner": {"total_steps": 4096, "learning_rate": 5e-4, "max_policy_lag": 1}})
    assert ros_parameters(run_processes(config)["learner"])["learning_rate"] == "0.0005"


def test_the_policy_init_std_reaches_the_learner_and_a_bad_one_is_refused():
    assert ros_parameters(run_processes(run_config_from_dict({"init_std": 0.3}))["learner"])["init_std"] == "0.3"
    with pytest.raises(ValueError, match="init_std"):
        run_config_from_dict({"init_std": 0.0})


def test_a_token_pooling_run_publishes_tokens_and_records_what_it_cannot_remake():
    """pooling "map" reaches the learner, makes the encoder node publish tokens, and leaves the tokens and the
    rollouts (which hold them) out of the recording; a conflicting setting is refused at load."""
    processes = run_processes(run_config_from_dict({"pooling": "map", "num_sim_nodes": 2}))
    assert json.loads(ros_parameters(processes["learner"])["pooling"]) == "map"
    assert json.loads(ros_parameters(processes["encoder"])["output"]) == "tokens"
    recorder = ros_parameters(processes["recorder"])
    assert json.loads(recorder["exclude"]) == ["/precontrol/rollouts", "/sim0/tokens", "/sim1/tokens"]
    assert "/sim0/images:" in recorder["topics"] and "RolloutChunk" not in recorder["topics"]
    embedding_run = run_processes(run_config_from_dict({}))
    assert json.loads(ros_parameters(embedding_run["encoder"])["output"]) == "embeddings"
    assert "exclude" not in ros_parameters(embedding_run["recorder"])
    with pytest.raises(ValueError, match=r"\[learner\] sets \['pooling'\]: set them at the top level"):
        run_config_from_dict({"learner": {"pooling": "map"}})
    with pytest.raises(ValueError, match="output 'tokens' does not suit pooling 'embedding'"):
        run_config_from_dict({"parameters": {"encoder": {"output": "tokens"}}})
    with pytest.raises(ValueError, match="pooling must be one of"):
        run_config_from_dict({"pooling": "cls"})
    with pytest.raises(ValueError, match="pooling 'keypoints' needs obs_kind 'pixels'"):
        run_config_from_dict({"pooling": "keypoints", "obs_kind": "oracle"})


def test_the_shared_fields_have_one_default_everywhere():
    """The trainer, the learner node and a run config build on the same classes, with no default overridden."""
    for base, configs in (
        (PolicySetup, (TrainConfig, LearnerNodeConfig, RunConfig)),
        (TrainingBudget, (TrainConfig, LearnerNodeConfig)),
    ):
        for field in dataclasses.fields(base):
            defaults = {config.__name__: getattr(config(), field.name) for config in configs}
            assert set(defaults.values()) == {getattr(base(), field.name)}, (field.name, defaults)


def test_a_node_refuses_an_undeclared_parameter_override():
    """rclpy ignores `-p` of an undeclared parameter; the nodes exit 2 with the misspelt name and the valid ones."""
    result = subprocess.run(
        [sys.executable, "-m", "nodes.actor_node", "--ros-args", "-p", "horizon:=8", "-p", "horizn:=16"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env={**os.environ, "PRECONTROL_WEIGHTS_KEY": "ab" * 32},
    )
    assert result.returncode == 2, result.stderr
    assert "horizn" in result.stderr and "'horizon'" in result.stderr
