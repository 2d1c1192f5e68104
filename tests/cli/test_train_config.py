"""`mbrax train pets` parses PETSConfig itself: every nested field is a flag, the flat flags of
the first command line still work, bad choices are one line, and the run stores the nested
config."""

import dataclasses
import json

import pytest

from conftest import TINY_RUN
from mbrax.algos.pets import DEFAULT_ENSEMBLE, DEFAULT_FITTING, PETSConfig, PlannerConfig
from mbrax.cli import main
from mbrax.cli.common import UsageError, _parse
from mbrax.cli.train import TrainArgs, _pets_config, _stored_args
from mbrax.runs.rundir import to_jsonable


def config(*argv):
    return _pets_config(_parse(TrainArgs, list(argv), prog="mbrax train pets"))


def one_line_error(capsys, argv):
    code = main(["train", "pets", *argv])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith("mbrax: error: "), err
    return err[0]


def test_fields_the_flat_flags_never_reached_reach_the_config():
    cfg = config("--planner.decay", "1.5", "--planner.keep-elites", "0.5", "--fitting.elites",
                 "1", "--fitting.weight-decay", "1e-4", "--fitting.holdout", "0.1",
                 "--fitting.horizon", "3", "--fitting.no-bootstrap", "--ensemble.activation",
                 "tanh", "--safety.offset", "0.01", "--members", "2", "--particles",
                 "2")  # fmt: skip
    assert (cfg.planner.decay, cfg.planner.keep_elites) == (1.5, 0.5)
    assert (cfg.fitting.elites, cfg.fitting.weight_decay, cfg.fitting.holdout) == (1, 1e-4, 0.1)
    assert cfg.fitting.horizon == 3 and cfg.fitting.bootstrap is False
    assert cfg.ensemble.activation == "tanh" and cfg.safety.offset == 0.01
    assert cfg.planner.elites == 16  # --fitting.elites is not --planner.elites
    assert cfg.members_used == 1  # the fit's elites are what the planner propagates


def test_the_flat_flags_are_aliases_of_the_nested_ones():
    flat = config("--planner", "cem", "--horizon", "7", "--population", "32", "--elites", "4",
                  "--iterations", "2", "--momentum", "0.2", "--beta", "1", "--temperature", "2",
                  "--noise-std", "0.3", "--violation-penalty", "5", "--execute", "mean",
                  "--model-kind", "deterministic", "--members", "2", "--hidden", "8", "8",
                  "--max-epochs", "3", "--patience", "4", "--batch-size", "64",
                  "--learning-rate", "0.01", "--safety", "cbf", "--safety-gamma", "0.2",
                  "--safety-margin", "2", "--particles", "4", "--episodes", "3")  # fmt: skip
    nested = config("--planner.name", "cem", "--planner.horizon", "7", "--planner.population",
                    "32", "--planner.elites", "4", "--planner.iterations", "2",
                    "--planner.momentum", "0.2", "--planner.beta", "1", "--planner.temperature",
                    "2", "--planner.noise-std", "0.3", "--planner.violation-penalty", "5",
                    "--planner.execute", "mean", "--ensemble.kind", "deterministic",
                    "--ensemble.members", "2", "--ensemble.hidden", "8", "8",
                    "--fitting.max-epochs", "3", "--fitting.patience", "4",
                    "--fitting.batch-size", "64", "--fitting.learning-rate", "0.01",
                    "--safety.filter", "cbf", "--safety.gamma", "0.2", "--safety.kappa", "2",
                    "--particles", "4", "--episodes", "3")  # fmt: skip
    assert flat == nested
    assert flat.planner.name == "cem" and flat.ensemble.hidden == (8, 8)
    assert flat.safety.kappa == 2.0 and flat.episodes == 3
    # the defaults are the config's own, every one of them
    assert config().planner == type(flat.planner)() and config().fitting.patience == 10


def test_tiny_run_flags_and_keyword_construction_agree():
    parsed = _parse(TrainArgs, TINY_RUN[2:], prog="mbrax train pets")
    cfg = _pets_config(parsed)
    assert (cfg.planner.population, cfg.planner.elites, cfg.planner.horizon) == (16, 4, 8)
    assert (cfg.ensemble.hidden, cfg.ensemble.members, cfg.particles) == ((16,), 2, 2)
    assert cfg.fitting.max_epochs == 5 and cfg.episodes == 2 and parsed.quiet
    # the same arguments built in Python, as other commands build a run's arguments
    pets = PETSConfig(
        particles=2,
        planner=PlannerConfig(population=16, elites=4, horizon=8, iterations=1),
        ensemble=dataclasses.replace(DEFAULT_ENSEMBLE, hidden=(16,), members=2),
        fitting=dataclasses.replace(DEFAULT_FITTING, max_epochs=5),
    )
    built = TrainArgs(task="pendulum-swingup", episodes=2, quiet=True, pets=pets)
    assert built == parsed and _pets_config(built) == cfg


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--planner.name", "lbfgs"], "unknown planner 'lbfgs'; choose one of: cem, icem"),
        (["--planner", "lbfgs"], "unknown planner 'lbfgs'"),
        (["--planner.execute", "worst"], "unknown plan to execute 'worst'"),
        (["--propagation", "ts2"], "unknown propagation 'ts2'; choose one of: ts1"),
        (["--assignment", "sorted"], "unknown assignment 'sorted'"),
        (["--model", "nn"], "unknown model 'nn'"),
        (["--safety.filter", "qp"], "unknown safety filter 'qp'"),
        (["--ensemble.kind", "bayes"], "unknown model kind 'bayes'"),
        (["--ensemble.activation", "gelu"], "unknown activation 'gelu'"),
        (["--fitting.holdout", "1.5"], "holdout must be in [0, 1)"),
        (["--planner.decay", "x"], "--planner.decay"),
        (["--fitting.elites", "x"], "--fitting.elites"),
        (["--members"], "--members"),
        (["--obs", "pixels"], "unknown obs 'pixels'; choose one of: state"),
    ],
)
def test_a_bad_value_is_one_line_and_status_2(tmp_path, capsys, argv, fragment):
    out = tmp_path / "never"
    line = one_line_error(capsys, [*argv, "--out", str(out)])
    assert fragment in line, line
    assert not out.exists()


def test_help_lists_nested_flags_with_their_short_forms_and_defaults(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "pets", "--help"])
    assert exc.value.code in (0, None)
    text = capsys.readouterr().out
    for flag in ("--planner.decay", "--fitting.weight-decay", "--fitting.elites",
                 "--planner.elites", "--horizon", "--members", "--safety.kappa",
                 "{cem,icem,mppi,random}", "{ts1,tsinf,mean,all}"):  # fmt: skip
        assert flag in text, flag
    assert "--episodes" in text and "--planner.episodes" not in text


def test_the_run_stores_the_nested_config_and_its_run_options(tiny_run_dir):
    cfg = json.loads((tiny_run_dir / "config.json").read_text())
    assert cfg["pets"]["planner"]["decay"] == 1.25 and cfg["pets"]["fitting"]["elites"] is None
    assert cfg["pets"]["safety"]["filter"] == "none"  # defaults are written out too
    assert cfg["args"]["episodes"] == 2 and cfg["args"]["task"] == "pendulum-swingup"
    assert "horizon" not in cfg["args"] and "pets" not in cfg["args"]
    stored = _stored_args(tiny_run_dir)
    assert to_jsonable(_pets_config(stored)) == cfg["pets"]


def flatten(cfg: dict) -> dict:
    """A config.json as a run saved before the configs were nested would hold it."""
    pets, args = cfg["pets"], dict(cfg["args"])
    args.update(planner=pets["planner"]["name"], horizon=pets["planner"]["horizon"],
                members=pets["ensemble"]["members"], params=None, out=None,
                resume=None)  # fmt: skip
    pets = {**pets, "planner": dict(pets["planner"])}
    del pets["safety"], pets["planner"]["violation_penalty"]  # left out at their defaults
    return {**cfg, "args": args, "pets": pets}


def test_a_run_saved_with_flat_args_is_read_but_not_resumed(tiny_run_copy, capsys):
    cfg = json.loads((tiny_run_copy / "config.json").read_text())
    (tiny_run_copy / "config.json").write_text(json.dumps(flatten(cfg)))
    before = {p.name: p.read_bytes() for p in tiny_run_copy.iterdir()}
    line = one_line_error(capsys, ["--resume", str(tiny_run_copy), "--episodes", "3"])
    assert "cannot resume" in line and "older mbrax" in line, line
    assert {p.name: p.read_bytes() for p in tiny_run_copy.iterdir()} == before
    # eval and export read its config: the whole of it is in its `pets`
    stored = _stored_args(tiny_run_copy, "evaluate")
    assert to_jsonable(_pets_config(stored)) == cfg["pets"] and stored.task == cfg["task"]


def test_a_config_json_that_is_not_a_run_is_one_line(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"args": {}, "pets": {"wings": 2}}))
    with pytest.raises(UsageError, match="not an mbrax run config"):
        _stored_args(tmp_path, "evaluate")


def test_every_training_command_takes_the_observation_mode():
    from mbrax import tasks
    from mbrax.cli.ilqr import ILQRArgs
    from mbrax.cli.pilco import PILCOArgs
    from mbrax.cli.sac import SACArgs

    verbs = ((TrainArgs, "pets"), (ILQRArgs, "ilqr"), (PILCOArgs, "pilco"), (SACArgs, "sac"))
    for cls, verb in verbs:
        assert _parse(cls, ["--obs", "state"], prog=f"mbrax train {verb}").obs == "state"
    assert tasks.OBS_MODES == ("state", "positions", "pixels")
    args = _parse(TrainArgs, ["--obs", "positions", "--estimator", "ukf"], prog="mbrax train pets")
    assert args.obs == "positions" and _pets_config(args).estimator == "ukf"
    assert _pets_config(args).estimates == "smoothed"  # the default: RTS-smoothed states
    args = _parse(TrainArgs, ["--obs", "positions", "--estimator", "ekf", "--estimates",
                              "filtered"], prog="mbrax train pets")  # fmt: skip
    assert _pets_config(args).estimates == "filtered"
    with pytest.raises(ValueError, match="unknown observation mode 'depth'"):
        tasks.make("pendulum-swingup", obs="depth")


def test_pixels_are_refused_by_the_state_based_commands_in_one_line(tmp_path, capsys):
    out = tmp_path / "never"  # pixels wait for the latent models' commands
    line = one_line_error(capsys, ["--task", "cartpole-swingup", "--obs", "pixels", "--out",
                                   str(out)])  # fmt: skip
    assert "unknown obs 'pixels'" in line and "state, positions" in line, line
    assert not out.exists()


@pytest.mark.parametrize("flag", [["--heteroskedastic"], ["--process-noise", "0.1"]])
def test_noise_options_on_a_gymnasium_task_are_refused(tmp_path, capsys, flag):
    out = tmp_path / "never"
    line = one_line_error(capsys, ["--task", "Pendulum-v1", *flag, "--out", str(out)])
    assert "apply to built-in tasks only" in line, line
    assert not out.exists()


def test_members_alone_sets_one_particle_per_member():
    cfg = _pets_config(_parse(TrainArgs, ["--members", "3"], prog="mbrax train pets"))
    assert cfg.ensemble.members == 3 and cfg.particles is None and cfg.n_particles == 3
    cfg = _pets_config(_parse(TrainArgs, ["--members", "3", "--fitting.elites", "2"],
                              prog="mbrax train pets"))  # fmt: skip
    assert cfg.n_particles == 2  # the members used: the elites
    assert PETSConfig().n_particles == 5  # the default ensemble's five members
    cfg = _pets_config(_parse(TrainArgs, ["--particles", "10"], prog="mbrax train pets"))
    assert cfg.n_particles == 10
