"""Shared fixtures: a tiny hand-built instance whose episodes are worked out on paper."""

from __future__ import annotations

import os
import subprocess
import sys

# The suite runs in two pytest-xdist workers (pyproject addopts): on a GPU, two processes
# that each preallocate most of its memory would not fit.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# The suite's programs are tiny and compiled once each, so compiling is most of its time.
# XLA's CPU backend compiles them faster at optimisation level 0 (a third off
# tests/test_model.py on a 2-core host) and with its fusion emitters off (the older loop
# emitters: two to three times faster again, a training chunk at N = 6 from 16 s to 8 s,
# and it runs no slower). The rules tested hold with any setting; the benchmarks keep
# XLA's defaults. Each is set unless XLA_FLAGS already has it; the environment variables
# choose other values (JAXVRP_TEST_XLA_OPT=2 JAXVRP_TEST_XLA_FUSION_EMITTERS=true: as the
# benchmarks compile). XLA stops the process on a flag it does not know, and the fusion
# emitters' switch is gone from jax 0.11's XLA: it is set only where a short probe
# process accepts it (the result passes to the xdist workers in the environment).


def _xla_accepts(flag: str) -> bool:
    probe = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
    env = {**os.environ, "XLA_FLAGS": flag, "JAX_PLATFORMS": "cpu"}
    return (
        subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True).returncode == 0
    )


for flag, variable, value, probe in [
    ("xla_backend_optimization_level", "JAXVRP_TEST_XLA_OPT", "0", False),
    ("xla_cpu_use_fusion_emitters", "JAXVRP_TEST_XLA_FUSION_EMITTERS", "false", True),
]:
    flags = os.environ.get("XLA_FLAGS", "")
    unknown = os.environ.get("JAXVRP_TEST_XLA_UNKNOWN", "")  # probed and refused already
    if flag in flags or flag in unknown:
        continue
    setting = f"--{flag}={os.environ.get(variable, value)}"
    if probe and not _xla_accepts(setting):
        os.environ["JAXVRP_TEST_XLA_UNKNOWN"] = f"{unknown} {flag}"
    else:
        os.environ["XLA_FLAGS"] = f"{flags} {setting}".strip()

import jax  # noqa: E402

# Two host CPU devices in every worker (data-parallel tests, `test_parallel.py`): jax's
# CPU platform is split before any test starts it; single-device code runs on the
# first, with the host's threads as before. GPU / TPU platforms are not affected.
jax.config.update("jax_num_cpu_devices", int(os.environ.get("JAXVRP_TEST_CPU_DEVICES", "2")))

# XLA's persistent compilation cache, one per test session, in a temporary directory that
# the xdist workers share (made by the first process, passed on in the environment,
# removed at its exit): a program that two workers, or two tests' own jits, compile alike
# is compiled once and loaded after. JAXVRP_TEST_XLA_CACHE names another directory (kept),
# or "off".
_cache = os.environ.get("JAXVRP_TEST_XLA_CACHE", "")
if not _cache:
    import atexit
    import shutil
    import tempfile

    _cache = os.environ["JAXVRP_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="jaxvrp-xla-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
if _cache.lower() != "off":
    jax.config.update("jax_compilation_cache_dir", _cache)
    # programs that compile in under 0.3 s are faster to compile again than to store
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)

import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

from jaxvrp import VRPTW, EnvConfig, Instance  # noqa: E402

TINY_CONFIG = EnvConfig(num_customers=4, num_vehicles=2, horizon=100.0, dynamic_ratio=0.5)


def make_instance(config, depot, customers, ready, due, service, reveal, has_tw=None, speed=1.0):
    """An Instance from plain lists; one speed for every (vehicle, node) unless an array."""
    n, m = config.num_customers, config.num_vehicles
    has_tw = [True] * n if has_tw is None else has_tw
    speed = jnp.broadcast_to(jnp.asarray(speed, jnp.float32), (m, n + 1))
    return Instance(
        depot_xy=jnp.asarray(depot, jnp.float32),
        customer_xy=jnp.asarray(customers, jnp.float32),
        ready=jnp.asarray(ready, jnp.float32),
        due=jnp.asarray(due, jnp.float32),
        service=jnp.asarray(service, jnp.float32),
        has_tw=jnp.asarray(has_tw, bool),
        price=jnp.ones((n,), jnp.float32),
        reveal=jnp.asarray(reveal, jnp.float32),
        speed=speed,
    )


@pytest.fixture
def tiny_env():
    return VRPTW(TINY_CONFIG)


@pytest.fixture
def tiny_instance():
    """Depot (0, 0), speed 1 km/min everywhere, horizon 100.

    customer (node) | position | ready | due | service | reveal
    1               | (3, 4)   | 10    | 50  | 5       | 0      5 km from the depot
    2               | (0, 10)  | 0     | 8   | 3       | 0      10 km: unreachable by 8
    3               | (6, 8)   | 0     | 20  | 4       | 0      10 km
    4               | (0, 4)   | 0     | 100 | 5       | 30     dynamic, no window
    """
    return make_instance(
        TINY_CONFIG,
        depot=[0, 0],
        customers=[[3, 4], [0, 10], [6, 8], [0, 4]],
        ready=[10, 0, 0, 0],
        due=[50, 8, 20, 100],
        service=[5, 3, 4, 5],
        reveal=[0, 0, 0, 30],
        has_tw=[True, True, True, False],
    )
