"""Config overrides (`--set FIELD=VALUE`), the one preset table, the env settings nested in
TrainConfig (flat flags, old flat config.json files): no compiles."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import train as train_cli
from cdan_jax.config import (CHOICES, ENV_FLAGS, LEGACY_DEFAULTS, LEGACY_ENV_DEFAULTS, RANGES, ConfigError, EnvConfig, TrainConfig, apply_preset,
                             flag_fields, parse_override)
from cdan_jax.run import table1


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
    assert type(value) is type(TrainConfig().get(name))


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
    assert gpu.num_envs == 1024 and gpu.env.healthy_reward == 0.0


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


# ---------------------------------------------------------------------- one config source
# config.json as train.py wrote it before the env's settings were nested in TrainConfig.env
# (the smoke preset with three env settings changed): flat top-level keys, JSON lists
OLD_FLAT_CONFIG = {
    "algo": "baseline", "curriculum": "", "task_distribution": "seen", "mix_weight": 0.5, "stage_steps": 640,
    "seeds": [0], "wall_mode": "nearest", "episode_length": 120, "context_random_size": 4, "wall_rays": 3,
    "progress_scale": 33.0, "time_penalty": 0.0033, "ctrl_cost": 0.5, "goal_bonus": 1.0, "healthy_reward": 0.5,
    "num_envs": 16, "unroll_length": 20, "num_minibatches": 2, "update_epochs": 2, "learning_rate": 0.0003,
    "lr_decay": True, "max_grad_norm": 0.5, "gamma": 0.99, "gae_lambda": 0.95, "clip_eps": 0.2,
    "entropy_coef": 0.0, "value_coef": 0.5, "normalize_observations": True, "hidden_sizes": [32, 32],
    "activation": "tanh", "init_log_std": -1.0, "state_head": "critic", "state_loss_reduction": "mean",
    "state_loss_weight": 10.0, "de_weight": 1.0, "aux_optimizer": "shared", "grad_clip_scope": "global",
    "disc_input": "real", "disc_loss": "per_step", "disc_hidden": 16, "disc_learning_rate": 0.001,
    "disc_grad_clip": 1.5, "disc_loss_clip": 0.0, "de_windows": 4, "de_updates": 1, "sc_weight": 0.0033,
    "sc_disc_weight": 0.0033, "buffer_capacity": 64, "replay_batch": 4, "buffer_insert": 8,
    "sc_loss": "hidden_l2", "sc_replace": "ended", "diversity_reward": 0.0, "eval_episodes": 2,
    "eval_sampled": False, "eval_steps": 60, "diversity_episodes": 2, "iterations_per_call": 2,
    "checkpoint_every": 2, "devices": 0, "run_dir": "", "preset": "smoke",
}


def test_old_flat_config_json_loads_into_the_nested_env():
    cfg = TrainConfig.from_dict(OLD_FLAT_CONFIG)
    # the env the old trainer built: EnvConfig with its nine flat env fields copied, defaults
    # elsewhere (fields added to ENV_FLAGS since, such as wall_collider, take their defaults)
    old_env = {k: OLD_FLAT_CONFIG[k] for k in ENV_FLAGS if k in OLD_FLAT_CONFIG}
    assert len(old_env) == 9
    assert cfg.env == EnvConfig(**old_env, auto_reset=True)
    assert cfg == apply_preset("smoke").replace(episode_length=120, wall_rays=3, healthy_reward=0.5,
                                                **{k: v for k, v in LEGACY_DEFAULTS.items() if k not in OLD_FLAT_CONFIG})
    assert cfg.hidden_sizes == (32, 32) and cfg.seeds == (0,)
    # written back nested, it reads the same
    assert TrainConfig.from_dict(json.loads(cfg.to_json())) == cfg
    assert "healthy_reward" not in cfg.to_dict() and cfg.to_dict()["env"]["healthy_reward"] == 0.5


def test_from_dict_refuses_unknown_and_doubled_env_keys():
    with pytest.raises(ConfigError, match="unknown EnvConfig fields: bogus"):
        TrainConfig.from_dict({"env": {"bogus": 1}})
    with pytest.raises(ConfigError, match="unknown TrainConfig fields: bogus"):
        TrainConfig.from_dict({"bogus": 1})
    with pytest.raises(ConfigError, match="both flat and under env: wall_rays"):
        TrainConfig.from_dict({"wall_rays": 3, "env": {"wall_rays": 4}})


def test_resume_of_an_old_flat_run_dir(tmp_path, capsys):
    run = tmp_path / "old"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(dict(OLD_FLAT_CONFIG, run_dir=str(run))))
    args = train_cli.build_parser().parse_args(["--resume", str(run), "--episode-length", "120"])
    cfg, _ = train_cli.resume_config(args)  # a flag equal to the saved value is accepted
    assert cfg.env.episode_length == 120 and cfg.env.healthy_reward == 0.5 and cfg.run_dir == str(run)
    assert train_cli.main(["--resume", str(run), "--healthy-reward", "1"]) == 2
    assert capsys.readouterr().err == (f"error: --resume continues {run} with its saved settings; these flags "
                                       "would change it: --healthy-reward 1.0 (saved: 0.5)\n")


def test_flat_flags_and_set_reach_the_env(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert train_cli.main(["--preset", "paper-cpu", "--healthy-reward", "0", "--wall-mode", "union",
                           "--print-config"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["preset"] == "paper-cpu" and printed["num_envs"] == 64  # table1's preset, through train.py
    assert printed["env"]["healthy_reward"] == 0.0 and printed["env"]["wall_mode"] == "union"
    assert "healthy_reward" not in printed
    assert parse_override("wall-mode=none") == ("wall_mode", "none")
    assert apply_preset("smoke").replace(**dict([parse_override("episode_length=7")])).env.episode_length == 7


def test_a_shortened_flag_is_refused_not_read_as_the_flag_it_begins(capsys, tmp_path, monkeypatch):
    # argparse's default takes `--foo 1` for `--foot-slots 1` (the setting that lets feet into walls)
    monkeypatch.chdir(tmp_path)
    for flag in ("--foo", "--num-env"):
        assert train_cli.main(["--preset", "smoke", flag, "1", "--print-config"]) == 2
        assert f"unrecognized arguments: {flag} 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # --algos shortened
        table1.main(["--preset", "smoke", "--algo", "de", "--out", str(tmp_path / "t")])
    assert e.value.code == 2 and "unrecognized arguments: --algo de" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()
    assert table1.main(["--preset", "smoke", "--algos", "dsc", "--out", str(tmp_path / "t")]) == 2
    assert capsys.readouterr().err.startswith("error: --algos takes a comma-separated subset of baseline, de, sc, de+sc;")
    assert train_cli.main(["--preset", "smoke", "--foot-slots", "1", "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["env"]["foot_slots"] == 1


def test_one_healthy_reward_default_for_trainer_and_env():
    assert TrainConfig().env == EnvConfig() and EnvConfig().healthy_reward == 1.0


def test_env_settings_are_validated_under_their_flag_names():
    with pytest.raises(ConfigError, match=r"^--wall-mode must be one of nearest, union, none; got 'walls'$"):
        TrainConfig().replace(wall_mode="walls").validate()
    with pytest.raises(ConfigError, match=r"^--goal-bonus must be a finite number; got inf$"):
        TrainConfig().replace(goal_bonus=float("inf")).validate()
    with pytest.raises(ConfigError, match="env.auto_reset must be true"):
        TrainConfig(env=EnvConfig(brax_wrappers=True)).validate()
    assert set(ENV_FLAGS) <= set(flag_fields()) and "env" not in flag_fields()
    assert {"episode_length", "context_random_size", "wall_rays", "time_penalty", "ctrl_cost"} <= set(RANGES)
    assert "wall_mode" in CHOICES


def test_the_committed_run_dirs_load():
    """benchmarks/results holds run directories written before the nesting (flat config.json, some
    from before healthy_reward existed): each loads, with the env its trainer built."""
    paths = sorted((Path(__file__).resolve().parents[1] / "benchmarks" / "results").glob("**/config.json"))
    assert paths
    for path in paths:
        raw = json.loads(path.read_text())
        cfg = TrainConfig.from_dict(raw)
        if "env" in raw:  # nested: written with every env field
            assert cfg.env.healthy_reward == raw["env"]["healthy_reward"], path
        else:
            flat = {k: raw[k] for k in ENV_FLAGS if k in raw}
            assert cfg.env == EnvConfig(**{**LEGACY_ENV_DEFAULTS, **flat}), path
    # runs from before a0b8941 and 0107f67, with what their READMEs say they ran with: the head on
    # the actor, a summed L1 with its own Adam, D on predicted windows, soft-label SC on beaten
    # windows, mean-action evaluation only; the H100 pair also without the healthy bonus, std 1
    root = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
    for run in ("table1_paper_budget_h100/de_sc", "table1_paper_budget_cpu/sc", "de_ablation_cpu/de_seed1"):
        cfg = TrainConfig.from_dict(json.loads((root / run / "config.json").read_text()))
        assert (cfg.state_head, cfg.state_loss_reduction, cfg.aux_optimizer, cfg.disc_input, cfg.disc_loss,
                cfg.sc_loss, cfg.sc_replace, cfg.eval_sampled) == (
            "actor", "sum", "separate", "pred", "window", "soft_label", "beaten", False), run
    h100 = TrainConfig.from_dict(json.loads((root / "table1_paper_budget_h100/baseline/config.json").read_text()))
    assert (h100.env.healthy_reward, h100.init_log_std, h100.devices, h100.diversity_episodes) == (0.0, 0.0, 1, 0)


@pytest.mark.parametrize("given, expected", [
    ("", "--xla_cpu_enable_concurrency_optimized_scheduler=false"),
    ("--xla_backend_optimization_level=0",
     "--xla_backend_optimization_level=0 --xla_cpu_enable_concurrency_optimized_scheduler=false"),
    ("--xla_cpu_enable_concurrency_optimized_scheduler=true", "--xla_cpu_enable_concurrency_optimized_scheduler=true"),
])
def test_import_turns_off_the_xla_cpu_scheduler_that_hung_unless_xla_flags_names_it(given, expected):
    """`import cdan_jax` appends the flag that avoids the XLA:CPU hang
    (benchmarks/results/cpu_hang_check.json); a user's own setting of it is left alone."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if given:
        env["XLA_FLAGS"] = given
    out = subprocess.run([sys.executable, "-c", "import os, cdan_jax; print(os.environ['XLA_FLAGS'])"],
                         env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert out == expected


def test_a_saved_config_without_later_fields_keeps_its_behaviour():
    """`LEGACY_DEFAULTS`: a config.json written before `memory_eviction` / `sc_imitation_scope` /
    the two input-normalisation fields existed reloads with the values its run had, while a new
    config gets today's defaults."""
    fresh = apply_preset("gpu")
    assert (fresh.memory_eviction, fresh.sc_imitation_scope) == ("random", "past_stages")
    assert (fresh.normalize_context, fresh.normalize_position) == (False, False)
    old = fresh.to_dict()
    del old["memory_eviction"], old["sc_imitation_scope"], old["normalize_context"], old["normalize_position"]
    cfg = TrainConfig.from_dict(old)
    assert (cfg.memory_eviction, cfg.sc_imitation_scope) == ("ring", "all")
    assert (cfg.normalize_context, cfg.normalize_position) == (True, True)  # every run before the fields
    assert cfg.replace(memory_eviction="random", sc_imitation_scope="past_stages",
                       normalize_context=False, normalize_position=False) == fresh
    assert TrainConfig.from_dict(fresh.to_dict()) == fresh  # written today: read back as written


def test_a_stage_trains_whole_iterations_and_says_so():
    """stage_steps is a budget: a stage trains whole iterations, so paper-gpu's 1e6 is 9 x 1024 x 100
    = 921,600 env steps, and the console, table1 and the report say both numbers."""
    cfg = table1.resolve("paper-gpu", algo="baseline", seeds=(0,))
    assert (cfg.iterations_per_stage, cfg.trained_steps_per_stage) == (9, 921_600)
    assert cfg.stage_steps_text() == "921,600 env steps per stage (of --stage-steps 1,000,000: whole iterations of 102,400)"
    assert apply_preset("gpu").stage_steps_text() == "20,480,000 env steps per stage"
    from cdan_jax.analysis.report import _stage_steps_cell

    assert _stage_steps_cell(cfg.to_dict()).startswith("921,600 (of --stage-steps 1,000,000")
    assert _stage_steps_cell({"stage_steps": 5, "no_such_field": 1}) == "5"
