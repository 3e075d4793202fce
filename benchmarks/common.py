"""Shared helpers for the benchmarks: machine facts, timing, result files."""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent.parent / "results"
# The rolling-horizon sweeps (0.02 s a re-plan, 200 fixed instances, seed 12345) by fleet
# size M: every benchmark that pairs a policy with the re-planner reads them.
ROLLING_SWEEPS = {
    m: Path(__file__).resolve().parent / f"results/scale/rolling-m{m}" for m in (5, 10)
}

# Core setups on a CPU host. Each runs in its own process, since XLA reads these at start.
SETUPS = {
    "1-core": {
        "taskset": "0",
        "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    },
    "2-threads": {"taskset": None, "XLA_FLAGS": ""},
    "2-devices": {"taskset": None, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"},
    # Two devices, each running its part on one thread (no intra-op thread pool).
    "2-devices-1-thread": {
        "taskset": None,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2 --xla_cpu_multi_thread_eigen=false",
    },
}
# Two independent `1-core` processes, one per core, each on half the batch, timed at the
# same moments (`barrier`): data parallelism with no communication at all, the ceiling
# of what two devices on this host can reach.
PROCESSES_SETUP = "2-processes"


def cpu_facts() -> dict:
    """CPU model, core counts and Python version, from /proc/cpuinfo (imports no jax, so
    the PyTorch anchor's worker can use it too)."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
    }


def machine_info() -> dict:
    """CPU model, core count, versions: stated next to every figure."""
    import jax

    return {
        **cpu_facts(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def timed(fn, *args, repeats: int = 5, inner: int = 1):
    """(first-call seconds, best steady-state seconds per call, result).

    Each repeat makes `inner` calls back to back (so dispatch overlaps execution, as in a
    training loop), then blocks; the best repeat counts, to filter out a noisy host.
    """
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            out = fn(*args)
        out = jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t0) / inner)
    return first, best, out


def matmul_peak(n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of `jit(a @ b)` on n x n float32 matrices: the same-run anchor of a host
    whose speed drifts between days."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    _, best, _ = timed(jax.jit(lambda a, b: a @ b), a, b, repeats=repeats)
    return 2 * n**3 / best / 1e9


def best_matmul_peak(sizes: list[int], repeats: int = 5) -> dict:
    """The best `matmul_peak` over square sizes: {gflops, size, by_size {n: gflops}}."""
    by_size = {n: matmul_peak(n, repeats) for n in sizes}
    best_n = max(by_size, key=by_size.get)
    return {"gflops": by_size[best_n], "size": best_n, "by_size": by_size}


def _worker(script: str, setup: str, extra_args: list[str], core: str | None = None):
    """(command, environment) of `script --worker SETUP ...` with that setup's XLA flags,
    pinned to the setup's cores (or to `core`)."""
    spec = SETUPS[setup]
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + spec["XLA_FLAGS"]).strip()
    cmd = [sys.executable, script, "--worker", setup, *extra_args]
    cores = core if core is not None else spec["taskset"]
    if cores is not None:
        cmd = ["taskset", "-c", cores, *cmd]
    return cmd, env


def run_worker(script: str, setup: str, extra_args: list[str], src: str | None = None) -> dict:
    """Runs `script --worker SETUP ...` in a fresh process with that setup's core
    pinning and XLA flags (and with the jaxvrp checkout `src` first on its path, to
    measure other code in the same run); returns the JSON it prints on its last line."""
    cmd, env = _worker(script, setup, extra_args)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {setup} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_workers(script: str, per_process_args: list[list[str]]) -> list[dict]:
    """`PROCESSES_SETUP`: one `1-core` worker per argument list, each pinned to its own
    core, all at once, meeting at `barrier` (a fresh directory) before each timing; the
    JSON each prints on its last line."""
    import tempfile

    world = len(per_process_args)
    with tempfile.TemporaryDirectory() as rendezvous:
        procs = []
        for rank, args in enumerate(per_process_args):
            sync = ["--barrier", rendezvous, "--rank", str(rank), "--world", str(world)]
            cmd, env = _worker(script, "1-core", [*args, *sync], core=str(rank))
            procs.append(
                subprocess.Popen(
                    cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
                )
            )
        outs = [proc.communicate() for proc in procs]
    for proc, (_, err) in zip(procs, outs, strict=True):
        if proc.returncode != 0:
            raise RuntimeError(f"worker of {PROCESSES_SETUP} failed:\n{err[-4000:]}")
    return [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]


def barrier(rendezvous: str | None, name: str, rank: int, world: int, timeout: float = 600):
    """Waits until all `world` workers sharing the directory `rendezvous` reach `name`
    (no-op without one)."""
    if rendezvous is None:
        return
    root = Path(rendezvous)
    (root / f"{name}.{rank}").touch()
    deadline = time.monotonic() + timeout
    while not all((root / f"{name}.{r}").exists() for r in range(world)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"barrier {name!r}: not every worker arrived in {timeout:.0f} s")
        time.sleep(0.01)


def paired(a, b) -> tuple[float, float]:
    """(mean, 95% half-width) of the paired differences a - b (NaN width for one pair)."""
    import numpy as np

    d = np.asarray(a, float) - np.asarray(b, float)
    ci = 1.96 * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
    return float(d.mean()), float(ci)


def rolling_rewards(n: int, m: int, k2: int | None = None):
    """Rewards [200] of the rolling horizon (0.02 s) at (M-1, `k2`) (default N, the full
    view) on the fixed instances of the sweep at fleet size `m` (`ROLLING_SWEEPS`)."""
    import numpy as np

    data = np.load(ROLLING_SWEEPS[m] / "rewards.npz")
    return data[f"N={n}, M={m}|rolling_horizon|{m - 1}|{n if k2 is None else k2}"]


def greedy_rewards(env, model, params, instances, view: str = "fo", k2: int | None = None):
    """Rewards [I] of the greedy `ModelPolicy` of `params` on `instances` at k1 = M-1 and
    `k2` (default N, the full view), one jitted evaluator."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxvrp.eval import make_evaluator
    from jaxvrp.policy.model import ModelPolicy

    cfg, num = env.config, int(instances.due.shape[0])
    run = make_evaluator(env, lambda p: ModelPolicy(model, p, view=view, greedy=True))
    k1 = jnp.full((num,), cfg.num_vehicles - 1, jnp.int32)
    k2s = jnp.full((num,), cfg.num_customers if k2 is None else k2, jnp.int32)
    return np.asarray(jax.jit(run)(params, jax.random.key(0), instances, k1, k2s)["reward"])


def stamp() -> dict:
    """When, from which revision and on what a result was measured: every result file
    carries it (no file renamed by hand to say so)."""
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        rev, dirty = "", ""
    facts = cpu_facts()
    return {
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "revision": (rev + ("+dirty" if dirty else "")) or None,
        "host": f"{facts['cpu']} ({facts['cpu_count']} cores), Python {facts['python']}",
    }


def write_results(name: str, payload: dict, table: str, out_dir: Path | None = None) -> Path:
    """Writes `name.json` and `name.md` (the table), both stamped with the date, the git
    revision and the host (`stamp`), and returns the JSON path."""
    out_dir = RESULTS if out_dir is None else out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    stamped = stamp()
    path = out_dir / f"{name}.json"
    path.write_text(json.dumps({"stamp": stamped, **payload}, indent=2))
    head = f"Measured {stamped['date_utc']} at revision {stamped['revision']} on {stamped['host']}."
    (out_dir / f"{name}.md").write_text(f"{head}\n\n{table}\n")
    return path


def markdown_table(headers: list[str], rows: list[list]) -> str:
    def fmt(x):
        if isinstance(x, float):
            return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.3g}"
        if isinstance(x, int):
            return f"{x:,}"
        return str(x)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


def baseline_package(src: Path) -> str:
    """A copy of `src`/jaxvrp importable as `jaxvrp_base` (imports rewritten)."""
    root = Path(tempfile.mkdtemp(prefix="jaxvrp_base_"))
    dst = root / "jaxvrp_base"
    shutil.copytree(src / "jaxvrp", dst, ignore=shutil.ignore_patterns("policies"))
    for f in dst.rglob("*.py"):
        text = f.read_text()
        text = re.sub(r"\bjaxvrp\.", "jaxvrp_base.", text)
        text = re.sub(r"from jaxvrp import", "from jaxvrp_base import", text)
        f.write_text(text)
    sys.path.insert(0, str(root))
    return "jaxvrp_base"
