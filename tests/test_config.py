"""One preset loader for policies, training settings and experiments: names or files, ``base:`` chains, overrides."""

import pytest

from mamba_policy.config import PolicyConfig, list_presets, load_policy_config, load_preset
from mamba_policy.sweep import Experiment, load_experiment
from mamba_policy.train import TrainConfig, load_run_config


def test_every_kind_lists_and_loads_its_presets_into_its_dataclass():
    expected = {"policy": PolicyConfig, "train": TrainConfig, "experiment": Experiment}
    for kind, schema in expected.items():
        names = list_presets(kind)
        assert names, kind
        for name in names:
            assert isinstance(load_preset(kind, name), schema)
    assert {"paper", "cpu", "quickstart"} <= set(list_presets("train"))
    assert "main_table" in list_presets("experiment")
    # a policy preset inherits its base's keys and gets its own name
    small = load_preset("policy", "dp3_small")
    assert small.name == "dp3_small" and small.down_dims == [64, 128, 256]
    assert small.block == load_preset("policy", "dp3").block


def test_train_presets_inherit_with_base_from_a_file(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text("base: cpu\nlr: 5.0e-4\nepochs: 7\n")
    cpu = load_preset("train", "cpu")
    short = load_preset("train", path, ["warmup_steps=3"])
    assert (short.lr, short.epochs, short.warmup_steps) == (5.0e-4, 7, 3)
    assert (short.batch_size, short.eval_every, short.checkpoint_every) == (cpu.batch_size, cpu.eval_every,
                                                                            cpu.checkpoint_every)
    # the same file as a run's training preset, with a file path base two levels down
    (tmp_path / "shorter.yaml").write_text("base: short.yaml\nepochs: 3\n")
    run = load_run_config("metaworld/reach", "dp3_small", str(tmp_path / "shorter.yaml"), ["train.lr=1e-3"])
    assert (run.train.epochs, run.train.lr, run.train.batch_size) == (3, 1e-3, cpu.batch_size)


def test_experiments_inherit_with_base_and_merge_budgets(tmp_path):
    path = tmp_path / "mini.yaml"
    path.write_text("base: main_table\nname: mini\nseeds: [0]\n"
                    "budgets:\n  cpu: {final_eval_envs: 2}\n  tiny: {train_preset: cpu, final_eval_episodes: 3}\n")
    full = load_experiment("main_table")
    mini = load_experiment(path)
    assert mini.name == "mini" and mini.seeds == [0]
    assert mini.tasks == full.tasks and [m.name for m in mini.methods] == ["dp3", "mamba_policy"]
    cpu = load_experiment(path, "cpu")  # the base's budget, one field changed by the file
    assert cpu.final_eval_envs == 2 and cpu.train_preset == "cpu"
    assert cpu.overrides == load_experiment("main_table", "cpu").overrides
    tiny = load_experiment(path, "tiny", ["final_eval_seed=7"])
    assert (tiny.train_preset, tiny.final_eval_episodes, tiny.final_eval_seed) == ("cpu", 3, 7)
    assert set(mini.budgets) == {"cpu", "smoke", "tiny"}


def test_policy_files_inherit_too(tmp_path):
    path = tmp_path / "wide.yaml"
    path.write_text("base: mamba_policy_small\nblock: {use_attention: false}\n")
    cfg = load_policy_config(path, ["horizon=8"], task="metaworld/reach")
    small = load_policy_config("mamba_policy_small")
    assert cfg.down_dims == small.down_dims and cfg.horizon == 8 and not cfg.block.use_attention
    assert cfg.block.mixer == small.block.mixer and cfg.state_dim is not None


def test_preset_errors_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="unknown train preset 'nope'; available: cpu, paper, quickstart"):
        load_preset("train", "nope")
    with pytest.raises(ValueError, match=r"unknown policy preset 'nope'; available: .*mamba_policy_small"):
        load_preset("policy", "nope")
    with pytest.raises(ValueError, match=r"unknown experiment 'nope'; presets: .*main_table.*\(or pass a YAML file\)"):
        load_preset("experiment", "nope")
    with pytest.raises(ValueError, match="unknown preset kind 'robot'; kinds: policy, train, experiment"):
        load_preset("robot", "x")
    with pytest.raises(ValueError, match=r"invalid training configuration: override no_such=1: unknown key train.no_such; known: seed"):
        load_preset("train", "cpu", ["no_such=1"])
    with pytest.raises(ValueError, match=r"override lr=fast: train.lr must be a number, got a string 'fast'"):
        load_preset("train", "cpu", ["lr=fast"])
    with pytest.raises(ValueError, match="overrides must look like key=value"):
        load_preset("policy", "dp3", ["horizon"])
    with pytest.raises(FileNotFoundError, match="no train preset file"):
        load_preset("train", tmp_path / "missing.yaml")
    (tmp_path / "a.yaml").write_text("base: b.yaml\nlr: 1.0\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ValueError, match="inherits from itself"):
        load_preset("train", tmp_path / "a.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(ValueError, match="must be a YAML mapping"):
        load_preset("train", tmp_path / "list.yaml")
