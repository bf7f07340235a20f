"""The scripts' one parser (tdm_mbrl.args over tyro), the one module of seeds, and the typed
planner signatures."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import pytest

from tdm_mbrl.args import check_dims, parse_args
from tdm_mbrl.controllers import CEM, MPPI
from tdm_mbrl.controllers.optim import CEMSettings, MPPISettings
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.train import TrainConfig
from tdm_mbrl.world_model import WorldModelConfig


@dataclass
class Args:
    """A script's arguments: its own knobs and the library's configs, nested."""

    out_dir: str = "outputs/demo"
    """where results go"""
    max_steps: int | None = None
    """steps per episode (None: the env's)"""
    gif: bool = True
    """write a GIF"""
    model: WorldModelConfig = field(
        default_factory=lambda: WorldModelConfig(3, 1, context_length=32, n_layer=2, n_embd=64)
    )
    """the world model"""
    train: TrainConfig = field(default_factory=lambda: TrainConfig(**TrainConfig.schedule(3000)))
    """its training"""
    planner: MPPISettings | CEMSettings = field(default_factory=lambda: CEMSettings(horizon=25))
    """the planner"""


def small() -> Args:
    base = Args()
    return dataclasses.replace(
        base, max_steps=25, model=dataclasses.replace(base.model, context_length=20)
    )


PRESETS = {"small": small}


def test_nested_library_configs_are_flags_with_their_defaults():
    args = parse_args(Args, [])
    assert args == Args()
    args = parse_args(
        Args,
        ["--model.n-layer", "3", "--train.lr", "3e-4", "--train.betas", "0.9", "0.99",
         "--planner.num-elites", "4", "--max-steps", "10", "--no-gif"],
    )  # fmt: skip
    assert (args.model.n_layer, args.model.n_embd, args.model.context_length) == (3, 64, 32)
    assert args.train.lr == 3e-4 and args.train.betas == (0.9, 0.99)
    assert args.train.steps == 3000 and args.train.val_every == 300
    # A union of settings takes its default's type: CEM's flags, no subcommand.
    assert isinstance(args.planner, CEMSettings) and args.planner.num_elites == 4
    assert args.planner.horizon == 25 and args.max_steps == 10 and not args.gif


def test_a_preset_is_one_flag_and_every_other_flag_overrides_it():
    args = parse_args(Args, ["--preset", "small"], presets=PRESETS)
    assert args == small()
    args = parse_args(
        Args, ["--model.n-layer", "1", "--preset", "small", "--max-steps", "None"], presets=PRESETS
    )
    assert args.model == WorldModelConfig(3, 1, context_length=20, n_layer=1, n_embd=64)
    assert args.max_steps is None
    assert parse_args(Args, [], presets=PRESETS) == Args()  # no preset: the defaults


def test_unknown_presets_and_flags_exit_2(capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_args(Args, ["--preset", "huge"], presets=PRESETS)
    assert exit_info.value.code == 2 and "invalid choice: 'huge'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        parse_args(Args, ["--preset", "small"])  # this script has no presets
    assert exit_info.value.code == 2
    with pytest.raises(SystemExit) as exit_info:
        parse_args(Args, ["--n-layer", "3"])  # no flat copy of a nested setting
    assert exit_info.value.code == 2


def test_help_shows_nested_settings_defaults_presets_and_no_data_dims(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit) as exit_info:
        parse_args(Args, ["--preset", "small", "--help"], presets=PRESETS)
    out = capsys.readouterr().out
    assert exit_info.value.code == 0
    assert "--model.n-layer INT" in out and "--train.lr FLOAT" in out and "--max-steps" in out
    assert "--preset {small}" in out and "Defaults below: preset small" in out
    assert "(default: 20)" in out  # the preset's context length, shown as the default
    assert "where results go" in out and "the world model" in out  # the fields' docstrings
    # The data's dimensions are no flags.
    assert "obs-dim" not in out and "action-dim" not in out
    with pytest.raises(SystemExit):
        parse_args(Args, ["--model.obs-dim", "4"])


def test_check_dims_names_both_sides():
    cfg = WorldModelConfig(3, 1)
    assert check_dims(cfg, 3, 1) is cfg
    with pytest.raises(ValueError, match="obs_dim=3, action_dim=1; the data has obs_dim=6"):
        check_dims(cfg, 6, 3)


@pytest.mark.parametrize("planner, settings", [(MPPI, MPPISettings), (CEM, CEMSettings)])
def test_planners_take_their_settings_and_override_every_field(planner, settings):
    from tdm_mbrl.envs.model_based import ModelBasedEnv
    from tdm_mbrl.envs.pendulum import PendulumDynamics

    env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1")
    assert planner.Settings is settings
    # The defaults are the dataclass's; an instance is taken as it is.
    assert planner(env).optimizer.settings() == planner(env, settings()).optimizer.settings()
    chosen = settings(horizon=7, num_samples=33, seed=5)
    got = planner(env, chosen).optimizer.settings()
    assert got.pop("noise_sigma") == [0.5 * 4.0 if planner is MPPI else 0.25 * 4.0]  # of the range
    assert got == {k: v for k, v in dataclasses.asdict(chosen).items() if k != "noise_sigma"}
    # Every field of the settings and of the objective is a keyword override.
    for f in dataclasses.fields(settings):
        if f.type in ("int", int):
            value = f.default + 1
            assert getattr(planner(env, **{f.name: value}).optimizer, f.name) == value, f.name
        elif f.type in ("float", float):
            value = f.default + 0.05
            got = getattr(planner(env, **{f.name: value}).optimizer, f.name)
            assert got == pytest.approx(value), f.name
    objective = planner(env, gamma=0.9, prior_samples=2)
    assert (objective.gamma, objective.prior_samples) == (0.9, 0)  # no prior: no prior samples
    assert {f.name for f in dataclasses.fields(ObjectiveSettings)} == {"gamma", "prior_samples"}
    with pytest.raises(TypeError, match="unknown planner setting\\(s\\) colour"):
        planner(env, colour="red")
    with pytest.raises(TypeError, match=f"settings must be a {settings.__name__}"):
        planner(env, ObjectiveSettings())


def test_seed_helpers_live_in_one_module_and_keep_their_old_names():
    from tdm_mbrl import seeds
    from tdm_mbrl.controllers.closed_loop import seed_list as closed_loop_seed_list
    from tdm_mbrl.envs import real

    assert real.seed_list is seeds.seed_list
    assert closed_loop_seed_list is seeds.seed_list
    assert real.data_reset_seed is seeds.data_reset_seed
    assert (real.DATA_SEED_BASE, real.DATA_SEED_STRIDE) == (10**9, 10**6)
    assert seeds.parse_seeds("0-2,7") == [0, 1, 2, 7]
    with pytest.raises(ValueError, match="empty seed range"):
        seeds.parse_seeds("3-1")
    # Training runs' own episodes: above every evaluation (0-99) and tuning (1000+) start,
    # below every data start.
    assert seeds.train_seed_start(2) == 12_000
    assert seeds.refit_round_seeds(2, 3) == [[10_000, 10_001, 10_002], [10_003, 10_004, 10_005]]
    assert 10_000 <= seeds.train_seed_start(999, seeds.PLAN_SEED_OFFSET) < seeds.DATA_SEED_BASE


@dataclass
class _TwoSchedules:
    """A constant-lr preset next to a cosine one."""

    constant: TrainConfig = field(default_factory=lambda: TrainConfig.mbrl_lib_pets("cartpole"))
    cosine: TrainConfig = field(default_factory=TrainConfig)


@pytest.mark.parametrize("lr", [1e-3, 1e-5], ids=["raised", "lowered"])
def test_a_constant_lr_preset_stays_constant_at_the_given_lr(lr):
    from tdm_mbrl.train import lr_at

    # The presets' constant schedule is min_lr=None: --*.lr moves the whole schedule.
    args = parse_args(_TwoSchedules, ["--constant.lr", str(lr), "--cosine.lr", "3e-3"])
    assert (args.constant.lr, args.constant.min_lr) == (lr, None)
    assert lr_at(0, args.constant) == lr_at(10**6, args.constant) == lr
    # A cosine schedule keeps its floor; a floor given with the lr is kept as given.
    assert (args.cosine.lr, args.cosine.min_lr) == (3e-3, 1e-5)
    given = parse_args(_TwoSchedules, ["--constant.lr", "1e-3", "--constant.min-lr", "1e-4"])
    assert (given.constant.lr, given.constant.min_lr) == (1e-3, 1e-4)
    held = parse_args(_TwoSchedules, ["--cosine.min-lr", "None"])
    assert held.cosine.min_lr is None and lr_at(10**6, held.cosine) == held.cosine.lr
    assert parse_args(_TwoSchedules, []).constant == TrainConfig.mbrl_lib_pets("cartpole")


def test_a_mistyped_flag_is_one_line_and_exit_code_2(capsys):
    @dataclass
    class Args:
        num_steps: int = 1
        """steps to take"""

    with pytest.raises(SystemExit) as exit_info:
        parse_args(Args, ["--num-step", "2"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert err.startswith("error: Unrecognized options: --num-step") and err.count("\n") == 1
    assert "--num-steps" in err  # tyro's suggestion is kept
    # A bare value (an env id typed as a positional argument) is told that arguments are flags.
    with pytest.raises(SystemExit):
        parse_args(Args, ["Pendulum-v1"])
    err = capsys.readouterr().err
    assert err.startswith("error: Unrecognized options: Pendulum-v1 (every argument is a flag")
    assert err.count("\n") == 1
