"""The numerics pass of ``make test`` really compiles for the restricted instruction set.

``make test`` runs the tests marked ``numerics`` a second time under
``XLA_FLAGS=--xla_cpu_max_isa=AVX``, so that what they assert is seen to hold on code generated
without AVX2, FMA or AVX-512 as well. XLA only warns about a value it does not know and then
compiles for the host, so this test checks that the flag took effect: the machine code XLA
emits for a small fused kernel differs from the code it emits without the flag.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

# XLA's names, lowest first, and the /proc/cpuinfo flag that says the host has each
LEVELS = [("SSE4_2", "sse4_2"), ("AVX", "avx"), ("AVX2", "avx2"), ("AVX512", "avx512f")]

PROBE = """
import jax, jax.numpy as jnp
def probe_kernel(x, y, z):
    return jnp.sin(x) * y + z
x = jnp.linspace(0.0, 1.0, 4096)
jax.jit(probe_kernel)(x, x, x).block_until_ready()
"""


def host_level() -> int:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return -1
    flags = set(re.search(r"^flags\s*:(.*)$", text, re.M).group(1).split())
    return max((i for i, (_, f) in enumerate(LEVELS) if f in flags), default=-1)


def kernel_object(tmp_path: Path, xla_flags: str) -> bytes:
    """The object code XLA emits for ``probe_kernel`` under ``xla_flags``."""
    dump = tmp_path / f"dump{len(list(tmp_path.iterdir()))}"
    env = {**os.environ, "XLA_FLAGS": f"{xla_flags} --xla_dump_to={dump}".strip()}
    subprocess.run([sys.executable, "-c", PROBE], env=env, check=True, capture_output=True)
    objs = sorted(dump.glob("*probe_kernel*.o"))
    assert objs, f"XLA dumped no object file for the probe kernel in {sorted(dump.iterdir())}"
    return b"".join(o.read_bytes() for o in objs)


def test_max_isa_flag_takes_effect(tmp_path):
    flags = os.environ.get("XLA_FLAGS", "")
    match = re.search(r"--xla_cpu_max_isa=(\S+)", flags)
    if match is None:
        pytest.skip("not running under --xla_cpu_max_isa (make test's numerics pass sets it)")
    names = [n for n, _ in LEVELS]
    assert match.group(1).upper() in names, f"XLA does not know --xla_cpu_max_isa={match[1]}"
    if host_level() <= names.index(match.group(1).upper()):
        pytest.skip("the host has no instruction set above the requested one")
    unrestricted = re.sub(r"--xla_cpu_max_isa=\S+", "", flags)
    assert kernel_object(tmp_path, flags) != kernel_object(tmp_path, unrestricted)
