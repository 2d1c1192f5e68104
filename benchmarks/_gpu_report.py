"""The BENCHMARKS.md sections and the JSON figures of ``gpu_speed.py``, from its rows."""

from __future__ import annotations

MPPI_GENERIC_4090 = 42e6  # trajectories/s reported by MPPI-Generic on an RTX 4090
TARGET_HZ = 60.0
# which skipped or failed parts belong to which section (the parts' names start so)
_PREFIXES = {
    "gpu_mppi": ("MPPI",),
    "gpu_planning": ("PETS", "planning", "make run"),
    "gpu_sac": ("SAC",),
    "gpu_world_model": ("RSSM", "world"),
}
_TITLES = {
    "gpu_mppi": "MPPI trajectories per second",
    "gpu_planning": "PETS-size planning latency",
    "gpu_sac": "SAC updates per second",
    "gpu_world_model": "RSSM (PlaNet / Dreamer world model) updates per second",
}


def _where(row) -> str:
    return "this machine's CPU" if row.get("on_cpu") else "device"


def _header(name: str, head: dict) -> str:
    f = head["facts"]
    dev = f["device_kind"]
    extra = [f"compute capability {f['compute_capability']}"] if "compute_capability" in f else []
    extra += [f[k] for k in ("nvidia_smi", "cuda_plugin") if k in f]
    dev += f" ({'; '.join(extra)})" if extra else ""
    return (
        f"## GPU speed: {_TITLES[name]} ({f['device_kind']})\n\n"
        f"{head['date']}, {dev}; host {head['machine']}; commit {head['commit']}; "
        f"`{head['command']}` (all four GPU sections in {head['wall_s']:.0f} s of wall time, "
        f"compilation included). Float32 matmul precision: {f['matmul_precision']}, unless a "
        "row names another. Trace and compile: `jit(...).lower()` and `.compile()`; every call "
        "waited for (`block_until_ready`), medians over the calls after the first.\n"
    )


def _footer(name: str, head: dict) -> str:
    lines = []
    mine = lambda s: s.startswith(_PREFIXES[name])  # noqa: E731
    skipped = [s for s in head["skipped"] if mine(s)]
    failed = [s for s in head["errors"] if mine(s)]
    if skipped:
        lines.append("Skipped to stay within the time budget: " + "; ".join(skipped) + ".")
    if failed:
        lines.append("Failed: " + "; ".join(failed) + ".")
    return ("\n" + "\n".join(lines) + "\n") if lines else ""


def _ref(ref) -> str:
    return f"{ref['machine']}, {ref['date']}" if ref else "none recorded"


def mppi_md(rows, episode, refs) -> str:
    lines = [
        "Rally task, the 2 x 32 tanh MLP of `mppi_rally.py` on the body velocities (random "
        "weights), Euler kinematics, `mbrax.planners.mppi` with one update and fresh noise per "
        "call; one jitted call plans from the rally start with the warm start carried.",
        "",
        "| samples x horizon | precision | on | trace s | compile s | ms / call | "
        "trajectories / s | MLP GFLOP/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['samples']:,} x {r['horizon']} | {r['precision']} | {_where(r)} | "
                     f"{r['trace_s']:.2f} | {r['compile_s']:.2f} | {r['ms']:.3f} | "
                     f"{r['traj_per_s'] / 1e6:.2f} M | {r['mlp_gflops']:.0f} |")  # fmt: skip
    best = max((r for r in rows if r["horizon"] == 100 and not r["on_cpu"]),
               key=lambda r: r["traj_per_s"], default=None)  # fmt: skip
    lines.append("")
    if best:
        ratio = best["traj_per_s"] / MPPI_GENERIC_4090
        lines.append(f"Best at horizon 100: {best['traj_per_s'] / 1e6:.1f} M trajectories/s "
                     f"({best['samples']:,} samples), {ratio:.2f}x the "
                     "roughly 42 M/s MPPI-Generic reports on an RTX 4090 (its own dynamics, "
                     "sizes and GPU; a scale, not a side-by-side).")  # fmt: skip
    if episode:
        ref = refs.get("rally_episode")
        cpu = f"; {ref['value']:.1f} ms per step on {_ref(ref)}" if ref else ""
        met = "met" if episode["hz"] >= TARGET_HZ else "not met"
        lines.append(f"Closed loop at the AutoRally size (2,560 x 150) fused in one `lax.scan` "
                     f"(`mppi_rally.fast_episode`, {episode['steps']} steps): "
                     f"{episode['ms_per_step']:.3f} ms per control step, {episode['hz']:.0f} Hz "
                     f"(target {TARGET_HZ:.0f} Hz: {met}), "
                     f"{episode['traj_per_s'] / 1e6:.2f} M trajectories/s; trace "
                     f"{episode['trace_s']:.2f} s, compile {episode['compile_s']:.2f} s"
                     f"{cpu}.")  # fmt: skip
    return "\n".join(lines)


def planning_md(rows, refs) -> str:
    desc = {
        "pets_size": "PETS-size: CEM pop 500, 5 iters, H 30, 20 particles, 5x4x200, obs 17, act 6",
        "make_run_default": "`make run` default: iCEM pop 160, 3 iters, H 25, 5 particles, "
        "5x3x128, obs 5, act 1",
    }
    lines = [
        "`planning_vs_mbrl.py`'s mbrax side: a random-weight Gaussian ensemble, TS-infinity, "
        "one jitted planning call per action with the warm start carried. CPU reference: "
        "that benchmark's mbrax figure (`benchmarks/results/planning_vs_mbrl.json`).",
        "",
        "| configuration | precision | on | trace s | compile s | ms / action | model evals / s "
        "| CPU reference ms (speedup) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = refs.get(r["config"])
        vs = f"{ref['value']:.1f} ({ref['value'] / r['ms']:.1f}x)" if ref else "none"
        lines.append(f"| {desc[r['config']]} | {r['precision']} | {_where(r)} | "
                     f"{r['trace_s']:.2f} | {r['compile_s']:.2f} | {r['ms']:.2f} | "
                     f"{r['model_evals_per_s'] / 1e6:.1f} M | {vs} |")  # fmt: skip
    lines.append("")
    for key in ("pets_size", "make_run_default"):
        if refs.get(key) and any(r["config"] == key for r in rows):
            lines.append(f"CPU reference for {key}: {_ref(refs[key])}.")
    dev = [r for r in rows if r["config"] == "pets_size" and not r["on_cpu"]]
    host = [r for r in rows if r["config"] == "pets_size" and r["on_cpu"]]
    if dev and host:
        lines.append(f"Same run, same program on this machine's CPU: {host[0]['ms']:.0f} ms "
                     f"per action, {host[0]['ms'] / dev[0]['ms']:.1f}x the device's.")  # fmt: skip
    return "\n".join(lines)


def sac_md(rows) -> str:
    lines = [
        "`SAC.update_many`: one jitted `lax.scan` of updates (critics, actor, temperature, "
        "Polyak targets), each on a minibatch drawn from a buffer of 100,000 random transitions "
        "of cartpole-swingup's sizes; actor and twin critics 2 x 256 ReLU (the paper's).",
        "",
        "| batch | updates per call | trace s | compile s | ms / call | updates / s "
        "| transitions / s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['batch']} | {r['updates_per_call']} | {r['trace_s']:.2f} | "
                     f"{r['compile_s']:.2f} | {r['ms']:.1f} | {r['updates_per_s']:,.0f} | "
                     f"{r['transitions_per_s'] / 1e6:.2f} M |")  # fmt: skip
    return "\n".join(lines)


def wm_md(rows, refs) -> str:
    lines = [
        "`world_model_speed.py`'s preset and measurement: random-action pixel episodes of "
        "cartpole-swingup (64 x 64 RGB, uint8), each update samples 16 chunks of 32 steps and "
        "takes one Adam step of the ELBO; encoder and decoder at depth 16, GRU 200, hidden "
        "200. The first update's wall time (sampling and update compiled) stands for compile.",
        "",
        "| latent | state size | params | first update s | updates / s | frames / s "
        "| CPU reference updates / s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ref = refs.get(f"wm_{r['latent']}")
        vs = f"{ref['value']:.2f} ({r['updates_per_s'] / ref['value']:.0f}x)" if ref else "none"
        lines.append(f"| {r['latent']} | {r['state_size']} | {r['params']:,} | "
                     f"{r['compile_s']:.1f} | {r['updates_per_s']:.2f} | "
                     f"{r['frames_per_s']:,.0f} | {vs} |")  # fmt: skip
    ref = refs.get("wm_gaussian")
    if ref and rows:
        lines += ["", f"CPU reference: {_ref(ref)}."]
    return "\n".join(lines)


def sections(rows: dict, episode, refs: dict, head: dict) -> dict[str, str]:
    """``{section name: markdown}``; the caller adds the device to the names."""
    bodies = {
        "gpu_mppi": mppi_md(rows["mppi"], episode, refs),
        "gpu_planning": planning_md(rows["planning"], refs),
        "gpu_sac": sac_md(rows["sac"]),
        "gpu_world_model": wm_md(rows["world_model"], refs),
    }
    return {k: _header(k, head) + "\n" + v + "\n" + _footer(k, head) for k, v in bodies.items()}


def _fig(name: str, value: float, unit: str, **extra) -> dict:
    return {"name": name, "value": value, "unit": unit, **extra}


def figures(rows: dict, episode, refs: dict) -> list[dict]:
    """The headline figures for ``benchmarks/results/gpu_speed_<device>.json``."""
    out = []
    dev = lambda rs: [r for r in rs if not r.get("on_cpu")]  # noqa: E731
    mppi = [r for r in dev(rows["mppi"]) if r["precision"].startswith("JAX's default")]
    h100 = [r for r in mppi if r["horizon"] == 100]
    if h100:
        best = max(h100, key=lambda r: r["traj_per_s"])
        out.append(_fig("mppi_h100_best_traj_per_s", best["traj_per_s"], "1/s",
                        samples=best["samples"]))  # fmt: skip
    for r in mppi:
        if r["horizon"] == 150:
            out += [_fig("mppi_autorally_ms_per_call", r["ms"], "ms"),
                    _fig("mppi_autorally_traj_per_s", r["traj_per_s"], "1/s"),
                    _fig("mppi_autorally_compile_s", r["compile_s"], "s")]  # fmt: skip
    if episode:
        out += [_fig("mppi_autorally_episode_ms_per_step", episode["ms_per_step"], "ms",
                     target={"max": 1e3 / TARGET_HZ}),
                _fig("mppi_autorally_episode_hz", episode["hz"], "Hz")]  # fmt: skip
    for r in dev(rows["planning"]):
        if not r["precision"].startswith("JAX's default"):
            continue
        name = r["config"]
        out += [_fig(f"{name}_ms_per_action", r["ms"], "ms"),
                _fig(f"{name}_compile_s", r["compile_s"], "s")]  # fmt: skip
        if refs.get(name):
            out.append(_fig(f"{name}_speedup_vs_cpu_reference", refs[name]["value"] / r["ms"],
                            "x"))  # fmt: skip
    for r in rows["sac"]:
        out += [_fig(f"sac_b{r['batch']}_updates_per_s", r["updates_per_s"], "1/s"),
                _fig(f"sac_b{r['batch']}_compile_s", r["compile_s"], "s")]  # fmt: skip
    for r in rows["world_model"]:
        out += [_fig(f"wm_{r['latent']}_updates_per_s", r["updates_per_s"], "1/s"),
                _fig(f"wm_{r['latent']}_first_update_s", r["compile_s"], "s")]  # fmt: skip
    return out
