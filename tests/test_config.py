"""Config overrides (`--set FIELD=VALUE`) and the Table 1 presets: no compiles."""

from __future__ import annotations

import pytest

from cdan_jax.config import ConfigError, TrainConfig, parse_override
from cdan_jax.experiments import table1


@pytest.mark.parametrize("text, expected", [
    ("healthy_reward=0", ("healthy_reward", 0.0)),
    ("num-envs=64", ("num_envs", 64)),
    ("seeds=0,1,2", ("seeds", (0, 1, 2))),
    ("lr_decay=false", ("lr_decay", False)),
    ("lr_decay=1", ("lr_decay", True)),
    ("algo=de+sc", ("algo", "de+sc")),
])
def test_parse_override_types_values_like_the_field(text, expected):
    name, value = parse_override(text)
    assert (name, value) == expected
    assert type(value) is type(getattr(TrainConfig(), name))


@pytest.mark.parametrize("text, message", [
    ("bogus=1", "TrainConfig field"),
    ("num_envs", "FIELD=VALUE"),
    ("num_envs=lots", "cannot read 'lots' as int"),
    ("lr_decay=maybe", "cannot read 'maybe' as bool"),
])
def test_parse_override_errors(text, message):
    with pytest.raises(ConfigError, match=message):
        parse_override(text)


def test_table1_presets_resolve_and_set_overrides_them():
    cpu = table1.resolve("paper-cpu", algo="de+sc", seeds=(0,))
    assert (cpu.num_envs, cpu.num_minibatches, cpu.update_epochs, cpu.stage_steps) == (64, 16, 10, 1_000_000)
    assert cpu.iterations_per_stage * cpu.num_minibatches * cpu.update_epochs == 156 * 16 * 10
    gpu = table1.resolve("paper-gpu", algo="baseline", **dict([parse_override("healthy_reward=0")]))
    assert gpu.num_envs == 1024 and gpu.healthy_reward == 0.0


def test_table1_bad_set_is_one_line_error(capsys, tmp_path):
    assert table1.main(["--preset", "smoke", "--set", "num_envs=lots", "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: --set num_envs: cannot read 'lots' as int"


def test_table1_refuses_a_used_model_dir_like_train_py(capsys, tmp_path):
    used = tmp_path / "t" / "baseline"
    used.mkdir(parents=True)
    (used / "config.json").write_text("{}")
    assert table1.main(["--preset", "smoke", "--algos", "baseline", "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert err == (f"error: run directory {used} exists; pass --overwrite to replace it, or continue it "
                   f"with: python train.py --resume {used}\n")
