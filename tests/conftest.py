"""Fixtures shared across the test files, and the suite's compilation cache."""

import contextlib
import hashlib
import os
import re
import shutil
from pathlib import Path


def _cpu_flags() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    found = re.search(r"^flags\s*:(.*)$", text, re.M)
    return " ".join(sorted(found.group(1).split())) if found else "unknown"


# JAX's persistent compilation cache, set before JAX is imported (and inherited by the CLI runs
# the tests start as subprocesses): the many tests that build the same small planners and
# models then compile each executable once per suite instead of once per test. The directory is
# named after this CPU's instruction-set flags, so an executable is never loaded on a CPU it was
# not compiled for; XLA_FLAGS are part of JAX's cache key, so the numerics pass compiles its own.
_CACHE = (
    Path(__file__).resolve().parent.parent
    / ".pytest_cache"
    / ("jax-" + hashlib.sha256(_cpu_flags().encode()).hexdigest()[:12])
)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
# the tests run on the CPU even where the CUDA plugin is installed (`make bench-gpu`): their
# tolerances are derived for float32 on a CPU, not for TF32 matmuls on a GPU
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

# in case a plugin imported JAX before this file set the environment
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)

from mbrax.cli import main  # noqa: E402

# Files (or file::test) whose tests make test runs a second time on code generated for AVX only
# (marker `numerics`): solvers and the tolerances derived for them, which must hold on any x86-64
# CPU: the safety QP, the Riccati recursions and iLQR's box QP, the shared minimiser. Kept to
# what runs in well under a minute on 2 cores.
NUMERICS = (
    "safety/test_cbf.py::test_qp_reaches_the_optimum_on_random_problems",
    "safety/test_cbf.py::test_qp_degenerate_problems",
    "safety/test_cbf.py::test_qp_infeasible_within_the_box_is_solved_with_slack",
    "safety/test_cbf.py::test_qp_float32_inputs_inside_an_outer_float32_jit",
    "safety/test_cbf.py::test_halfspace_projection_closed_form",
    "planners/test_lqr.py",
    "planners/test_ilqr.py::test_box_qp_matches_scipy",
    "planners/test_ilqr.py::test_linear_quadratic_matches_tvlqr",
    "test_optim.py",
    "test_numerics_isa.py",
)


# Tests that run the safety QP (marker `qp`): make test runs them apart, without the legacy loop
# emitters of the other tests' pass (TEST_XLA_FLAGS in the Makefile), which at optimisation level
# 0 miscompile the QP vmapped inside a scan: a box-of-walls rollout found no candidate within the
# KKT tolerance at 21 of 240 steps whose QPs, solved one by one, unbatched, or with more of the
# program's values as outputs, are exact to 1e-12; on the code users run they are exact too.
QP = (
    "safety/test_barriers.py",
    "safety/test_cbf.py",
    "safety/test_learned.py",
    "safety/test_robust_cbf.py",
    "estimation/test_belief_safety.py",
    "algos/test_pets.py::test_safety_filter_in_the_loop_logs_the_metrics_and_compiles_once",
    "algos/test_pets.py::test_oracle_with_filter_never_crosses_the_wall_and_blind_planner_does",
    "models/test_calibration.py::test_the_safety_margin_of_a_recalibrated_ensemble_shrinks_with_its_scale",
    "test_cli.py::test_train_with_safety_filter_logs_the_safety_metrics",
)


# Long learning runs (marker `learning`): tests whose claim is how well a method learns (a return
# against the oracle's, an error a method must beat), each with a benchmark measuring the same on
# a larger budget. `make test` leaves them out to stay within its time; `make test-learning` runs
# them.
LEARNING = (
    "algos/test_pets_models.py::test_icem_through_the_identified_cartpole_reaches_95_percent_of_the_oracle",
    "algos/test_pets_score.py::test_deterministic_ensemble_pets_closes_nine_tenths_of_the_gap_to_the_oracle",
    "algos/test_dagger_sysid.py::test_dagger_and_one_shot_fit_on_the_same_budget",
    "algos/test_ilqr_mpc.py::test_identified_model_from_a_few_hundred_random_transitions_swings_up",
    "models/test_models.py::test_multistep_loss_lowers_the_ten_step_error",
    "models/test_sparse_gp.py::test_sparse_gp_predicts_well_from_a_fifth_of_the_data",
    "models/test_models.py::test_gaussian_variance_is_calibrated_on_known_heteroskedastic_noise",
    "estimation/test_ilqr_on_estimate.py::test_ilqr_on_the_ekf_of_the_identified_model_tracks_the_cartpole",
    "models/test_models.py::test_learned_reward_head_matches_the_true_reward",
    "models/test_models.py::test_learned_termination_head_classifies_terminations",
    "models/test_models.py::test_deterministic_mlp_fits_a_smooth_map",
    "models/test_gp.py::test_fit_gp_recovers_sin_and_noise",
    "policies/test_sac.py::test_sac_approaches_the_clipped_lqr_return_in_3k_steps",
    "algos/test_pets_models.py::test_pets_through_a_gp_fits_replans_and_agrees_with_the_true_dynamics",
)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "learning: a long learning run, left out of make test (make test-learning)"
    )
    config.addinivalue_line("markers", "qp: runs the safety QP (make test runs these apart)")


def pytest_collection_modifyitems(config, items):
    root = Path(__file__).parent
    for item in items:
        path = item.path.relative_to(root).as_posix()
        name = f"{path}::{item.name.split('[')[0]}"
        if path in NUMERICS or name in NUMERICS:
            item.add_marker(pytest.mark.numerics)
        if name in LEARNING:
            item.add_marker(pytest.mark.learning)
        if path in QP or name in QP:
            item.add_marker(pytest.mark.qp)


# XLA compilations counted with a jax.monitoring listener on the backend-compile event, which
# fires once for every executable built (jit cache misses, eager ops seen for the first time).
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def count_compiles():
    """Yields a list that collects one entry per XLA compilation inside the block."""
    seen: list[float] = []

    def listener(event, duration, **_):
        if event == COMPILE_EVENT:
            seen.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


# A run small enough to train in seconds: the pendulum, one random and one MPC episode.
TINY_RUN = ["train", "pets", "--task", "pendulum-swingup", "--episodes", "2", "--population",
            "16", "--elites", "4", "--horizon", "8", "--iterations", "1", "--hidden", "16",
            "--members", "2", "--particles", "2", "--max-epochs", "5", "--quiet"]  # fmt: skip


@pytest.fixture(scope="session")
def tiny_run_dir(tmp_path_factory):
    """A finished tiny run (read-only: copy it with ``tiny_run_copy`` to change it)."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    assert main([*TINY_RUN, "--out", str(out)]) == 0
    return out


@pytest.fixture
def tiny_run_copy(tiny_run_dir, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(tiny_run_dir, dst)
    return dst


def metrics_rows(run_dir) -> list[dict]:
    """A run's metrics.csv as written (strings), one dict per row."""
    import csv

    with open(Path(run_dir) / "metrics.csv") as f:
        return list(csv.DictReader(f))


def assert_same_rows(a: list[dict], b: list[dict], keys) -> None:
    """Two runs' metrics rows agree exactly in ``keys``."""
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for k in keys:
            assert ra[k] == rb[k], (ra["episode"], k, ra[k], rb[k])
