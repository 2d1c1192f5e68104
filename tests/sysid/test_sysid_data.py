"""`mbrax sysid --data FILE --system NAME`: the user's own recorded data, from a CSV or an
npz, identify the simulator's parameters; the saved JSON drives the physics model; a bad
file or a contradictory option is one line and exit status 2, and nothing is overwritten.

The data come from the built-in tasks' simulators (RK4 with 4 substeps for the cart-pole, 2
for the pendulum), fitted by a model with its own RK4 step (2 substeps, `--substeps`): the
same equations, so the only mismatch is the integrator's, and the estimates must be within
the bias bound of ``test_sysid.py`` (B_i = |delta| sqrt((J^T J)^-1_ii) from the residuals
delta at the true parameters, plus 2 max B^2 for the second order), plus three of the
standard errors the fit reports (negligible on noise-free data, but what a user reads)."""

import functools
import json

import jax
import numpy as np
import pytest

from mbrax import sysid, tasks
from mbrax.cli import main
from mbrax.data import excitation
from mbrax.models import physics
from mbrax.models.physics_model import read_params, task_params

SUBSTEPS = 2  # the CLI's default model
CARTPOLE = tasks.make("cartpole-swingup")
PENDULUM = tasks.make("pendulum-swingup")
CARTPOLE_NAMES = sysid.STATE_NAMES["cartpole"]


@functools.cache
def simulated(task_name: str, episodes: int = 2, steps: int = 150):
    """Model-layout trajectories xs[E, T + 1, S], us[E, T, 1] of a task's own simulator under
    random steps, one seed per episode."""
    task = tasks.make(task_name)
    xs, us = [], []
    for seed in range(episodes):
        actions = excitation.random_steps(jax.random.PRNGKey(seed), steps, 1)
        x, u = sysid.collect(task, jax.random.PRNGKey(100 + seed), actions)
        xs.append(np.asarray(physics.from_task_state(task_params(task), x), np.float64))
        us.append(np.asarray(u, np.float64))
    return np.stack(xs), np.stack(us)


def run_cli(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def write_csv(path, columns: dict):
    """Columns (name -> values, numbers or strings) as a CSV, full float precision."""
    n = len(next(iter(columns.values())))
    cell = lambda v: v if isinstance(v, str) else repr(float(v))
    lines = [",".join(columns)] + [",".join(cell(c[i]) for c in columns.values()) for i in range(n)]
    path.write_text("\n".join(lines) + "\n")
    return path


def assert_within_bound(summary, true, dt, dataset, horizon=1):
    """|log(estimate / truth)| <= 3 s.e. + B_i + 2 max B^2 (see the module docstring)."""
    names = tuple(summary["names"])
    step = physics.make_step(dt, "rk4", SUBSTEPS)
    at = sysid.identify(step, dataset, true, names, max_iter=0, warn=False, horizon=horizon)
    bound = at.log_std_errors * np.sqrt(at.n_residuals - len(names))
    est = np.array([summary["estimates"][n] for n in names])
    se = np.array([summary["std_errors"][n] for n in names]) / est
    err = np.log(est / np.array([getattr(true, n) for n in names]))
    assert np.all(np.isfinite(bound)) and bound.max() < 0.05, bound  # a meaningful bound
    assert np.all(np.abs(err) <= 3 * se + bound + 2 * bound.max() ** 2), (names, err, bound)


def cartpole_transitions_csv(path):
    """The cart-pole's transitions in shuffled rows and columns, with an extra column."""
    xs, us = simulated("cartpole-swingup")
    x, u, x_next = xs[:, :-1].reshape(-1, 4), us.reshape(-1, 1), xs[:, 1:].reshape(-1, 4)
    order = np.random.default_rng(0).permutation(len(x))
    cols = {"next_" + n: x_next[order, i] for i, n in enumerate(CARTPOLE_NAMES)}
    cols["u"] = u[order, 0]
    cols["note"] = ["lab"] * len(x)  # ignored
    cols.update({n: x[order, i] for i, n in enumerate(CARTPOLE_NAMES)})
    write_csv(path, cols)
    return sysid.transitions_dataset(x, u, x_next)


# initial guesses 1.4 times the truth
GUESS = [a for kv in ("cart_mass=0.7", "pole_mass=0.7", "pole_length=0.84", "cart_friction=0.14")
         for a in ("--guess", kv)]  # fmt: skip


def test_cartpole_transitions_csv_identify_the_simulator(tmp_path, capsys):
    data = tmp_path / "cartpole.csv"
    dataset = cartpole_transitions_csv(data)
    out = tmp_path / "params.json"
    code, text, err = run_cli(["sysid", "--data", data, "--system", "cartpole", "--dt", "0.05",
                               *GUESS, "--out", out], capsys)  # fmt: skip
    assert code == 0, err
    header = text.splitlines()[1]
    assert "estimate" in header and "std error" in header and "true" not in header
    summary = json.loads(out.read_text())
    assert summary["system"] == "cartpole" and summary["layout"] == "transitions"
    assert tuple(summary["names"]) == CARTPOLE.free_params  # the task's identifiable set
    assert "true" not in summary and summary["converged"] and summary["warnings"] == []
    assert_within_bound(summary, task_params(CARTPOLE), 0.05, dataset)
    # the file drives the physics model of the task: the estimates, the rest the fit's values
    params = read_params(out, CARTPOLE)
    for name in CARTPOLE.free_params:
        assert getattr(params, name) == summary["estimates"][name]
    assert params.gear == task_params(CARTPOLE).gear

    # a wrong known gear (2x): masses and friction come out twice (an exact scaling symmetry)
    code, _, err = run_cli(["sysid", "--data", data, "--system", "cartpole", "--dt", "0.05",
                            "--fixed", "gear=20", *GUESS, "--out", out], capsys)  # fmt: skip
    assert code == 0, err
    summary = json.loads(out.read_text())
    assert summary["fixed"] == {"gear": 20.0} and summary["params"]["gear"] == 20.0
    true = task_params(CARTPOLE)
    double = {k: 2 * getattr(true, k) for k in ("cart_mass", "pole_mass", "cart_friction", "gear")}
    assert_within_bound(summary, true._replace(**double), 0.05, dataset)
    # the physics model it drives has the fixed gear, not the task's
    params = read_params(out, CARTPOLE)
    assert params.gear == 20.0 and params.cart_mass == summary["estimates"]["cart_mass"]


def test_cartpole_trajectories_npz_with_its_time_step_and_multiple_shooting(tmp_path, capsys):
    xs, us = simulated("cartpole-swingup")
    data = tmp_path / "cartpole.npz"
    np.savez(data, states=xs, actions=us, dt=0.05)
    out = tmp_path / "params.json"
    code, text, err = run_cli(["sysid", "--data", data, "--system", "cartpole", "--horizon", 3,
                               *GUESS, "--out", out], capsys)  # fmt: skip
    assert code == 0, err
    assert "300 steps in 2 trajectories" in text and "dt 0.05 s" in text
    summary = json.loads(out.read_text())
    assert summary["layout"] == "trajectories" and summary["dt"] == 0.05
    assert summary["horizon"] == 3 and summary["converged"] and summary["warnings"] == []
    true = task_params(CARTPOLE)
    assert_within_bound(summary, true, 0.05, sysid.make_dataset(xs, us, 3), horizon=3)
    read_params(out, CARTPOLE)


def test_pendulum_trajectories_csv_split_by_episode_time_step_from_t(tmp_path, capsys):
    """Episodes one after the other in the rows: a window across two of them would jump
    (and break the bound); the last row of each has no action."""
    xs, us = simulated("pendulum-swingup", episodes=3, steps=100)
    rows = xs.shape[1]
    cols = {"episode": [f"run{e}" for e in range(3) for _ in range(rows)],
            "t": np.tile(10.0 + 0.05 * np.arange(rows), 3),
            "theta": xs[..., 0].ravel(), "theta_dot": xs[..., 1].ravel(),
            "u": [v for e in range(3) for v in [*us[e, :, 0], ""]]}  # fmt: skip
    data = write_csv(tmp_path / "pendulum.csv", cols)
    out = tmp_path / "params.json"
    code, text, err = run_cli(["sysid", "--data", data, "--system", "pendulum", "--guess",
                               "mass=1.4", "--out", out], capsys)  # fmt: skip
    assert code == 0, err
    assert "300 steps in 3 trajectories" in text
    summary = json.loads(out.read_text())
    assert summary["dt"] == pytest.approx(0.05, rel=1e-9)
    assert tuple(summary["names"]) == PENDULUM.free_params
    assert summary["converged"] and summary["warnings"] == []
    assert_within_bound(summary, task_params(PENDULUM), 0.05, sysid.make_dataset(xs, us, 1))
    assert read_params(out, PENDULUM).mass == summary["estimates"]["mass"]
    with pytest.raises(ValueError, match="identifies a pendulum"):
        read_params(out, CARTPOLE)


def test_acrobot_npz_columns_default_free_set(tmp_path, capsys):
    """No acrobot task: the data come from a 10-substep RK4 of the model itself (link 1 and
    the gear known, the default); the damping defaults to 0, so its guess starts at 0.1."""
    true = physics.AcrobotParams(damping1=0.05, damping2=0.05)
    actions = excitation.random_steps(jax.random.PRNGKey(1), 300, 1, min_hold=5, max_hold=25,
                                      amplitude=0.5)  # fmt: skip

    def one(x, u):
        x = physics.step(true, x, u, 0.05, "rk4", 10)
        return x, x

    x0 = jax.numpy.array([0.2, 0.0, 0.0, 0.0])
    xs = np.asarray(jax.numpy.concatenate([x0[None], jax.lax.scan(one, x0, actions)[1]]))
    us = np.asarray(actions, np.float64)
    names = sysid.STATE_NAMES["acrobot"]
    data = tmp_path / "acrobot.npz"
    np.savez(data, dt=0.05, u=np.append(us[:, 0], np.nan),  # the last row's action: unused
             **{n: xs[:, i] for i, n in enumerate(names)})  # fmt: skip
    out = tmp_path / "params.json"
    code, _, err = run_cli(["sysid", "--data", data, "--system", "acrobot", "--out", out], capsys)
    assert code == 0, err
    summary = json.loads(out.read_text())
    assert summary["names"] == ["mass2", "com2", "inertia2", "damping1", "damping2"]
    assert summary["system"] == "acrobot" and summary["converged"] and not summary["warnings"]
    assert_within_bound(summary, true, 0.05, sysid.make_dataset(xs, us, 1))


# ---------------------------------------------------------------------------------------------
# Bad files and contradictory options: one line, exit status 2, --out untouched


def _columns(n=30, layout="transitions"):
    rng = np.random.default_rng(1)
    cols = {name: rng.normal(size=n) for name in CARTPOLE_NAMES}
    cols["u"] = rng.uniform(-1, 1, size=n)
    if layout == "transitions":
        cols.update({"next_" + name: rng.normal(size=n) for name in CARTPOLE_NAMES})
    return cols


def _csv(edit=None, layout="transitions", n=30):
    def make(tmp_path):
        cols = {k: [repr(float(v)) for v in c] for k, c in _columns(n, layout).items()}
        if edit:
            edit(cols)
        return write_csv(tmp_path / "data.csv", cols)

    return make


def _npz(**arrays):
    def make(tmp_path):
        np.savez(tmp_path / "data.npz", **arrays)
        return tmp_path / "data.npz"

    return make


def _raw(name, content: bytes):
    def make(tmp_path):
        (tmp_path / name).write_bytes(content)
        return tmp_path / name

    return make


def _set(name, row, value):
    def edit(cols):
        cols[name][row - 1] = value

    return edit


def _drop(*names):
    return lambda cols: [cols.pop(n) for n in names]


def _ragged(cols):
    cols["x"][2] = "0.1,0.2"  # the third data row (line 4) gets one field more


STATES = np.zeros((2, 21, 4))
ACTIONS = np.zeros((2, 20, 1))
BAD_STATES = STATES.copy()
BAD_STATES[1, 3, 2] = np.inf
DT = ["--dt", "0.05"]

BAD = {
    "missing file": (lambda p: p / "nothing.csv", DT, ["no data file", "nothing.csv"]),
    "unknown extension": (_raw("data.txt", b"x,u\n1,2\n"), DT, ["unknown extension '.txt'"]),
    "unreadable csv": (_raw("data.csv", b"\xff\xfe\x00\x81 binary"), DT, ["cannot read"]),
    "corrupt npz": (_raw("data.npz", b"not a zip archive"), DT, ["cannot read", "as npz"]),
    "missing columns": (_csv(_drop("theta", "next_theta_dot")), DT,
                        ["missing column(s) theta, next_theta_dot"]),
    "nan": (_csv(_set("theta", 5, "nan")), DT, ["column 'theta' row 5 (line 6)", "nan"]),
    "empty cell": (_csv(_set("x_dot", 7, ""), layout="trajectories"), DT,
                   ["column 'x_dot' row 7", "empty"]),
    "not a number": (_csv(_set("u", 2, "abc")), DT, ["column 'u' row 2", "not a number"]),
    "ragged row": (_csv(_ragged), DT, ["line 4 has 10 fields, the header 9"]),
    "inf in npz": (_npz(states=BAD_STATES, actions=ACTIONS), DT,
                   ["array 'states' at index (1, 3, 2)", "inf"]),
    "states vs actions": (_npz(states=STATES[:, :20], actions=ACTIONS), DT,
                          ["mismatched lengths", "one step more"]),
    "next states": (_npz(states=STATES[0], actions=ACTIONS[0, :21], next_states=STATES[0, :20]),
                    DT, ["mismatched lengths"]),
    "column lengths": (_npz(**{**_columns(), "u": np.zeros(29)}), DT,
                       ["mismatched lengths", "'u' 29"]),
    "state size": (_npz(states=STATES[..., :3], actions=ACTIONS), DT, ["S = 4"]),
    "rows for horizon": (_npz(states=STATES[:, :6], actions=ACTIONS[:, :5]),
                         [*DT, "--horizon", "10"], ["too few rows", "horizon 10"]),
    "horizon of transitions": (_csv(), [*DT, "--horizon", "2"], ["needs the trajectories"]),
    "irregular times": (_csv(lambda c: c.update(t=[str(0.05 * i + (i > 9)) for i in range(30)]),
                             layout="trajectories"), [], ["not uniform", "row 11"]),
    "no time step": (_csv(), [], ["no time step", "give --dt"]),
    "contradicting dt": (_npz(states=STATES, actions=ACTIONS, dt=0.05), ["--dt", "0.1"],
                         ["--dt 0.1 contradicts"]),
    "unknown --free": (_csv(), [*DT, "--free", "cart_mass", "wings"],
                       ["unknown parameter(s) wings"]),
    "unknown --fixed": (_csv(), [*DT, "--fixed", "wings=2"],
                        ["unknown parameter(s) wings in --fixed"]),
    "malformed --fixed": (_csv(), [*DT, "--fixed", "gear"], ["malformed --fixed 'gear'"]),
    "malformed --guess": (_csv(), [*DT, "--guess", "cart_mass=heavy"], ["malformed --guess"]),
    "free and fixed": (_csv(), [*DT, "--free", "gear", "--fixed", "gear=1"],
                       ["gear: both --free and --fixed"]),
    "simulator option": (_csv(), [*DT, "--signal", "chirp"], ["--signal do not mix"]),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_file_or_option_is_one_line_and_keeps_the_output(case, tmp_path, capsys):
    make, extra, fragments = BAD[case]
    data = make(tmp_path)
    out = tmp_path / "params.json"
    out.write_text("a previous result\n")
    code, text, err = run_cli(["sysid", "--data", data, "--system", "cartpole", *extra,
                               "--out", out], capsys)  # fmt: skip
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("mbrax: error: ")
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert out.read_text() == "a previous result\n"
    assert "estimate" not in text


def test_options_of_the_other_source_are_refused(capsys):
    code, _, err = run_cli(["sysid", "--task", "pendulum-swingup", "--fixed", "gear=1"], capsys)
    assert code == 2 and "--fixed go(es) with --data" in err and len(err.splitlines()) == 1
    code, _, err = run_cli(["sysid", "--data", "x.csv"], capsys)
    assert code == 2 and "--data needs --system" in err and len(err.splitlines()) == 1


def test_a_fit_that_breaks_down_is_one_line_and_keeps_the_output(tmp_path, capsys, monkeypatch):
    """Data the model cannot follow (mislabelled columns, wrong units) can drive the fit to
    non-finite predictions: a user error, not a traceback."""
    import mbrax.cli.sysid as cli_sysid

    def broken(step, data, init, free, horizon):
        raise np.linalg.LinAlgError("Eigenvalues did not converge")

    monkeypatch.setattr(cli_sysid, "_identify", broken)
    data = _csv()(tmp_path)
    out = tmp_path / "params.json"
    out.write_text("a previous result\n")
    code, _, err = run_cli(["sysid", "--data", data, "--system", "cartpole", *DT, "--out", out],
                           capsys)  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) == 1 and "broke down" in err, err
    assert out.read_text() == "a previous result\n"
