"""One registry of algorithms; configs documented field by field; --help generated from it."""

import dataclasses
import json

import pytest

from sdec_trl.cli import build_parser
from sdec_trl.training import (
    ALGORITHMS,
    NPGConfig,
    NPGTrainer,
    SACConfig,
    SACTrainer,
    config_from_dict,
    get_algorithm,
    load_config,
)
from sdec_trl.training.config import FeatureConfig, field_docs
from sdec_trl.training.recipes import make_config


def test_each_algorithm_is_registered_once_with_its_parts():
    assert sorted(ALGORITHMS) == ["dkuc", "npg", "sac"]
    assert get_algorithm("sac").config_class is SACConfig
    assert get_algorithm("sac").trainer_class is SACTrainer
    assert get_algorithm("npg").trainer_class is NPGTrainer
    for algorithm in ALGORITHMS.values():  # the CLI, stored configs and recipes read the same
        assert isinstance(make_config(algorithm.name), algorithm.config_class)
        restored = config_from_dict(algorithm.config_class().to_dict())
        assert type(restored) is algorithm.config_class
    with pytest.raises(
        ValueError, match=r"unknown algorithm 'ppo'; expected one of \['dkuc', 'npg', 'sac'\]"
    ):
        get_algorithm("ppo")
    with pytest.raises(ValueError, match="unknown algorithm 'ppo' in the stored config"):
        config_from_dict({"algo": "ppo"})


def test_feature_settings_are_declared_once():
    shared = {f.name for f in dataclasses.fields(FeatureConfig)}
    for cls in (SACConfig, NPGConfig):
        assert issubclass(cls, FeatureConfig)
        assert shared <= {f.name for f in dataclasses.fields(cls)}
        # not declared again in the algorithm's own class body
        assert not set(vars(cls).get("__annotations__", {})) & shared, cls.__name__
    assert "reward_scale" in {f.name for f in dataclasses.fields(SACConfig)}
    assert "reward_scale" not in {f.name for f in dataclasses.fields(NPGConfig)}
    with pytest.raises(ValueError, match="unknown features 'mlp' for npg"):
        NPGConfig(features="mlp")


def test_an_npg_config_of_the_previous_release_still_loads(tmp_path):
    old = NPGConfig().to_dict()
    old["reward_scale"] = 1.0  # 0.2 stored it, unused, for Algorithm 1
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert isinstance(load_config(tmp_path / "config.json"), NPGConfig)
    old["reward_scale"] = 3.0
    (tmp_path / "config.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="scales rewards, which npg does not"):
        load_config(tmp_path / "config.json")


def test_every_field_is_documented_and_the_help_says_what_it_means():
    for cls in (SACConfig, NPGConfig):
        docs = field_docs(cls)
        missing = [f.name for f in dataclasses.fields(cls) if len(docs.get(f.name, "")) < 10]
        assert not missing, f"{cls.__name__} fields without documentation: {missing}"
    parser = build_parser()
    train = parser._subparsers._group_actions[0].choices["train"]
    helps = {a.dest: a.help for a in train._actions}
    assert helps["tau"].startswith("Polyak coefficient of the target critic")
    assert "(default: 0.005)" in helps["tau"]
    assert "Nystrom landmarks" in helps["num_landmarks"]
    assert "critic" not in helps  # the --critic alias of --features mlp is gone
    for dest, text in helps.items():
        if dest in field_docs(SACConfig) or dest in field_docs(NPGConfig):
            assert not text.startswith("(default:"), dest


def test_reward_scaling_of_env_and_critic_come_from_one_function():
    from sdec_trl import make_system
    from sdec_trl.training import make_sac_components

    system = make_system("pendulum")
    parts = make_sac_components(SACConfig(reward_scale=0.3, compile=False), system)
    assert parts["critic"].module.reward_scale == 0.3
    assert parts["reward_transform"].scale.item() == pytest.approx(0.3)
    assert make_sac_components(SACConfig(compile=False), system)["reward_transform"] is None
