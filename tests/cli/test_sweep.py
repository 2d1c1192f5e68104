"""`mbrax sweep`: a sweep of 2 seeds on a local Ray instance of 2 CPUs survives a worker killed
in the middle of a trial and, started again, reruns nothing; a bad spec or an address nobody
answers at is one line, exit status 2, nothing written."""

import csv
import json
import logging
import os
import signal
import socket
import threading
import time
from pathlib import Path

import pytest

from mbrax.cli import main

ray = pytest.importorskip("ray")

# a tiny PETS run (point-mass: 50 steps an episode) checkpointed after every episode
SPEC = """\
algo = "pets"
task = "point-mass"
seeds = [0, 1]
[fixed]
episodes = 3
particles = 1
[fixed.planner]
population = 16
elites = 4
iterations = 1
[fixed.ensemble]
hidden = [8]
members = 1
[fixed.fitting]
max_epochs = 2
[grid]
"planner.horizon" = [3]
"""
# the same over two horizons: the trials' names and grids of a 2 x 2 sweep
SPEC_2X2 = SPEC.replace("[3]", "[3, 4]")


def write_spec(tmp_path: Path, text: str = SPEC) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    return path


def metrics(run_dir: Path) -> list[dict]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def trial_process(run_dir: Path) -> tuple[int, int] | None:
    """``(run pid, Ray worker pid)`` of the trial running in ``run_dir``: the child
    ``python -m mbrax.runs.sweep_trial WORKER_PID train ... --out run_dir``."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().decode().split("\0")
        except OSError:
            continue
        if "mbrax.runs.sweep_trial" in argv and str(run_dir) in argv:
            i = argv.index("mbrax.runs.sweep_trial")
            return int(proc.name), int(argv[i + 1])
    return None


def gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1].startswith("Z")
    except (OSError, IndexError):
        return True


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING, object_store_memory=100 * 2**20)  # fmt: skip
    yield
    ray.shutdown()


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="finds processes in /proc")
def test_a_worker_killed_mid_trial_is_retried_and_a_restart_reruns_nothing(
    tmp_path, local_ray, capsys
):
    spec, out = write_spec(tmp_path), tmp_path / "sweep"
    victim = out / "planner.horizon=3_seed=0"
    seen: dict = {}

    def kill_after_first_checkpoint():
        deadline = time.time() + 300
        while time.time() < deadline and not (victim / "checkpoint.npz").exists():
            time.sleep(0.02)
        found = trial_process(victim)
        if found is None:
            return
        seen["rows"] = len(metrics(victim))
        seen["done"] = (victim / "trial.json").exists()
        seen["child"], seen["worker"] = found
        os.kill(found[1], signal.SIGKILL)  # the Ray worker that runs the trial

    killer = threading.Thread(target=kill_after_first_checkpoint, daemon=True)
    killer.start()
    assert main(["sweep", str(spec), "--out", str(out)]) == 0
    killer.join(5)
    stdout = capsys.readouterr().out
    assert "worker" in seen, "the trial was not found running"
    assert 1 <= seen["rows"] < 3 and not seen["done"]  # killed in the middle of the trial
    assert gone(seen["child"])  # the run died with its worker

    summary = json.loads((out / "sweep.json").read_text())
    by_name = {t["name"]: t for t in summary["trials"]}
    assert sorted(by_name) == sorted(p.name for p in out.iterdir() if p.name.startswith("planner"))
    assert len(by_name) == 2 and {t["status"] for t in by_name.values()} == {"finished"}
    for name, t in by_name.items():
        rows = metrics(out / name)
        assert [int(r["episode"]) for r in rows] == [1, 2, 3], name
        assert (out / name / "trial.json").exists()
        cfg = json.loads((out / name / "config.json").read_text())
        assert cfg["seed"] == t["seed"] and cfg["pets"]["planner"]["horizon"] == t["params"][
            "planner.horizon"]  # fmt: skip
        want = 2 if name == victim.name else 1
        assert t["attempts"] == want, (name, t)
    failures = by_name[victim.name]["failures"]
    assert [f["reason"] for f in failures] == ["its Ray worker died"]
    assert f"{victim.name}: its Ray worker died; resuming it (retry 1 of 2)" in stdout
    log = (out / "logs" / f"{victim.name}.log").read_text().splitlines()
    starts = [ln for ln in log if ln.startswith("==> ")]
    assert len(starts) == 2 and f"--out {victim}" in starts[0], starts
    assert f"--resume {victim}" in starts[1]  # the retry resumed from the checkpoint

    # started again: every trial is skipped, nothing is run or rewritten
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.rglob("*")
              if p.is_file() and p.name != "sweep.json"}  # fmt: skip
    assert main(["sweep", str(spec), "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "2 trials of pets, 2 finished already" in stdout
    after = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.rglob("*")
             if p.is_file() and p.name != "sweep.json"}  # fmt: skip
    assert after == before
    summary = json.loads((out / "sweep.json").read_text())
    assert {t["status"] for t in summary["trials"]} == {"skipped"}

    # the sweep's folder is what `mbrax report` reads: one configuration of 2 seeds
    assert main(["report", str(out), "--out", str(tmp_path / "report")]) == 0
    md = (tmp_path / "report" / "report.md").read_text()
    rows = [ln.split(" | ") for ln in md.splitlines() if ln.startswith("| ") and "seeds" not in ln]
    assert len(rows) == 1 and rows[0][1] == "2", md


def assert_one_line(capsys, *fragments):
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("mbrax: error: "), err
    for f in fragments:
        assert f in err[0], err[0]


@pytest.mark.parametrize(
    "edit, fragments",
    [
        (("\"planner.horizon\"", "\"planner.horizn\""),
         ("has no field 'planner.horizn'", "did you mean 'planner.horizon'")),
        (("particles = 1", "particles = 1\nseed = 3"), ("field 'seed' cannot be swept",)),
        (("particles = 1", "particles = 1\nseeds = \"0-1\""), ("field 'seeds' cannot be swept",)),
        (("[3]", "[3, -4]"), ("trial planner.horizon=-4_seed=0", "horizon must be positive")),
    ],
)  # fmt: skip
def test_a_bad_spec_is_one_line_and_writes_nothing(tmp_path, capsys, edit, fragments):
    spec = write_spec(tmp_path, SPEC.replace(*edit))
    before = sorted(tmp_path.rglob("*"))
    assert main(["sweep", str(spec), "--out", str(tmp_path / "sweep")]) == 2
    assert_one_line(capsys, *fragments)
    assert sorted(tmp_path.rglob("*")) == before


def test_an_address_nobody_answers_at_is_one_line_and_writes_nothing(tmp_path, capsys):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    spec = write_spec(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    t0 = time.perf_counter()
    code = main(["sweep", str(spec), "--address", f"127.0.0.1:{port}",
                 "--out", str(tmp_path / "sweep")])  # fmt: skip
    assert code == 2 and time.perf_counter() - t0 < 15
    assert_one_line(capsys, f"no Ray cluster answers at 127.0.0.1:{port} within 10 s")
    assert sorted(tmp_path.rglob("*")) == before


def test_a_yaml_spec_is_the_toml_spec(tmp_path):
    from mbrax.cli.sweep_spec import load_spec, trials

    yaml_spec = tmp_path / "sweep.yaml"
    yaml_spec.write_text(
        "algo: pets\ntask: point-mass\nseeds: [0, 1]\n"
        "fixed: {episodes: 3, particles: 1, planner: {population: 16, elites: 4, iterations: 1},"
        " ensemble: {hidden: [8], members: 1}, fitting: {max_epochs: 2}}\n"
        "grid: {planner.horizon: [3, 4]}\n"
    )
    toml = load_spec(write_spec(tmp_path, SPEC_2X2))
    assert load_spec(yaml_spec) == toml
    names = [t.name for t in trials(toml)]
    assert names == [f"planner.horizon={h}_seed={s}" for h in (3, 4) for s in (0, 1)]


def test_the_flags_grid_lists_and_override_the_specs_samples(tmp_path):
    from mbrax.cli.sweep_spec import load_spec, trials

    spec = load_spec(write_spec(tmp_path, SPEC_2X2), grid=("ensemble.hidden=[8,8],[16]",))
    assert spec.grid["ensemble.hidden"] == [[8, 8], [16]]
    assert len(trials(spec)) == 2 * 2 * 2  # horizons x hidden sizes x seeds
    text = SPEC + '[random]\nsamples = 4\n"fitting.learning_rate" = { loguniform = [1e-4, 1e-2] }\n'
    assert load_spec(write_spec(tmp_path, text)).samples == 4
    assert load_spec(write_spec(tmp_path, text), samples=2).samples == 2


def test_median_pruning_stops_a_trial_whose_best_is_below_the_finished_median(tmp_path):
    from mbrax.cli.sweep_prune import Pruning, curve, prune_reason

    rule, nan = Pruning(warmup=2, startup=2), float("nan")
    finished = [[1.0, 5.0, 9.0], [1.0, 3.0, 7.0], [0.0, 1.0, 2.0]]
    assert prune_reason([0.5], finished, rule) is None  # within the warm-up
    assert prune_reason([0.5, 2.0], finished, rule) == (
        "best return 2 in 2 rows, against the median 3 of 3 finished trials at row 2"
    )
    assert prune_reason([0.5, 4.0], finished, rule) is None
    assert prune_reason([9.0, 0.0], finished, rule) is None  # its best so far is what counts
    assert prune_reason([0.0] * 4, finished, rule) is None  # no finished trial reached row 4
    assert prune_reason([0.0, 0.0], finished[:1], rule) is None  # one finished: too few
    assert prune_reason([nan, nan], finished, rule).startswith("no finite return in 2 rows")
    loss = Pruning(metric="loss", minimise=True, warmup=1, startup=1)
    assert prune_reason([5.0], [[1.0]], loss) is not None
    assert prune_reason([0.5], [[1.0]], loss) is None

    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.csv").write_text("episode,return\r\n1,2.5\r\n2,x\r\n3,4")  # row 3 half-written
    assert curve(run, "return")[0] == 2.5 and len(curve(run, "return")) == 2
    assert curve(tmp_path / "none", "return") == []
