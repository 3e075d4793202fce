"""Run directories: the config beside the run, orbax checkpoints of the training state,
and `load_policy` (part of the stable public API).

A run directory holds:

- `config.json`: the `TrainConfig` (its model variant resolved), written when the run
  starts (and again only when a resume extends `iterations`);
- `run.json`: package versions, git revision, host, the expert's directory and the
  checkpoint of it that was loaded (stage 2; a resume must find the same);
- `metrics.jsonl`: one JSON object per iteration;
- `checkpoints/<iteration>/`: orbax checkpoints of the whole `TrainState` (parameters,
  optimiser states, log beta1, PRNG key, iteration), written atomically (orbax writes a
  temporary directory and renames it when complete, so a run killed during a save
  leaves its previous checkpoint as the latest complete one).

Nothing here unpickles: configs are JSON, checkpoints are orbax's array stores with
JSON metadata, restored into a structure built from the config.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

import jax

from jaxvrp.env.config import EnvConfig
from jaxvrp.policy.model import PolicyModel
from jaxvrp.shipped import POLICIES, shipped_policies
from jaxvrp.train.config import TrainConfig
from jaxvrp.train.stages import Stage, TrainState

CONFIG_FILE = "config.json"
RUN_FILE = "run.json"
METRICS_FILE = "metrics.jsonl"
CHECKPOINTS = "checkpoints"
DAMAGED = "damaged-checkpoints"  # checkpoints a resume could not read, set aside
LOCK_FILE = ".lock"  # held (flock) by the process training into the directory
# Policies that ship with the package: run directories (config.json + the final
# checkpoint) under jaxvrp/policies/, loaded by name (listed by jaxvrp.shipped, no JAX).
SHIPPED = POLICIES


def read_config(run_dir: str | os.PathLike) -> TrainConfig:
    """The `TrainConfig` of a run directory; `ValueError` if missing or unreadable."""
    path = Path(run_dir) / CONFIG_FILE
    if not Path(run_dir).is_dir():
        raise ValueError(f"{run_dir}: not a directory (expected a jaxvrp run directory)")
    if not path.is_file():
        raise ValueError(f"{run_dir}: no {CONFIG_FILE}; not a jaxvrp run directory")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable config ({e})") from None
    try:
        return TrainConfig.from_dict(data)
    except ValueError as e:
        raise ValueError(f"{path}: invalid config: {e}") from None


def write_json_atomic(path: Path, text: str) -> None:
    """Writes `text` to `path` via a temporary file and a rename (never half a file)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def config_differences(a: TrainConfig, b: TrainConfig, ignore=("iterations",)) -> list[str]:
    """Names of the fields (dotted for env / model) where two configs differ."""
    da, db = a.to_dict(), b.to_dict()
    out = []
    for name in sorted(set(da) | set(db)):
        if name in ignore:
            continue
        va, vb = da.get(name), db.get(name)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += [f"{name}.{k}" for k in sorted(set(va) | set(vb)) if va.get(k) != vb.get(k)]
        elif va != vb:
            out.append(name)
    return out


def run_info(expert_dir: str | None, expert_iteration: int | None = None) -> dict[str, Any]:
    """What is written beside a run: versions, git revision, host."""
    import flax
    import optax

    try:
        import orbax.checkpoint as ocp

        orbax_version = ocp.__version__
    except (ImportError, AttributeError):
        orbax_version = None
    from jaxvrp import __version__

    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=False,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=False,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev, dirty = "", ""
    return {
        "versions": {
            "jaxvrp": __version__,
            "jax": jax.__version__,
            "flax": flax.__version__,
            "optax": optax.__version__,
            "orbax-checkpoint": orbax_version,
            "python": platform.python_version(),
        },
        "git_revision": rev or None,
        "git_dirty": bool(dirty) if rev else None,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "host": platform.node(),
        "expert_dir": None if expert_dir is None else str(Path(expert_dir).resolve()),
        "expert_iteration": expert_iteration,
    }


# ---------------------------------------------------------------- checkpoints


def _manager(run_dir: Path, read_only: bool = False):
    import orbax.checkpoint as ocp

    # Readers use a manager that creates and cleans up nothing (orbax's read_only mode
    # does the same but logs warnings about the options it overrides).
    options = ocp.CheckpointManagerOptions(
        max_to_keep=None if read_only else 2,
        create=not read_only,
        enable_async_checkpointing=False,
        cleanup_tmp_directories=not read_only,
    )
    return ocp.CheckpointManager((run_dir / CHECKPOINTS).resolve(), options=options)


def save_checkpoint(run_dir: Path, state: TrainState) -> None:
    """Saves `state` under its iteration (atomically, synchronously)."""
    import orbax.checkpoint as ocp

    with _manager(run_dir) as mngr:
        mngr.save(int(state.iteration), args=ocp.args.StandardSave(state))
        mngr.wait_until_finished()


def latest_iteration(run_dir: Path) -> int | None:
    """The iteration of the latest complete checkpoint, None if there is none."""
    if not (run_dir / CHECKPOINTS).is_dir():
        return None
    with _manager(run_dir, read_only=True) as mngr:
        return mngr.latest_step()


def complete_iterations(run_dir: Path) -> list[int]:
    """The iterations of every complete checkpoint, newest first."""
    if not (run_dir / CHECKPOINTS).is_dir():
        return []
    with _manager(run_dir, read_only=True) as mngr:
        return sorted(mngr.all_steps(), reverse=True)


def restore_newest_readable(run_dir: Path, target: TrainState, at_most: int | None = None):
    """(state, iteration, damaged) for a resume: the newest complete checkpoint (at or
    before `at_most`) that restores, and the `ValueError`s of the newer ones that did
    not (`restore_checkpoint`), newest first. (None, None, damaged) if none restores."""
    damaged = []
    for step in complete_iterations(run_dir):
        if at_most is not None and step > at_most:
            continue
        try:
            return restore_checkpoint(run_dir, target, step), step, damaged
        except ValueError as e:
            damaged.append(e)
    return None, None, damaged


def set_aside(run_dir: Path, iteration: int) -> Path:
    """Moves checkpoint `iteration` out of `checkpoints/` into `damaged-checkpoints/`
    (kept for inspection; a resumed run saves that iteration again). Returns where."""
    dst = Path(run_dir) / DAMAGED / str(iteration)
    n = 0
    while dst.exists():  # damaged twice at the same iteration: keep both
        n += 1
        dst = Path(run_dir) / DAMAGED / f"{iteration}.{n}"
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(Path(run_dir) / CHECKPOINTS / str(iteration), dst)
    return dst


def restore_checkpoint(run_dir: Path, target: TrainState, iteration: int | None = None):
    """The `TrainState` of the latest complete checkpoint (or of `iteration`), restored
    into the structure of `target` (shapes and dtypes; e.g. `jax.eval_shape` of the
    stage's `init`), on the shardings of `target`'s arrays, else on jax's default
    device: a checkpoint of a data-parallel run (saved replicated over its
    devices) loads on any device count. `ValueError` if there is none or it cannot be
    read."""
    import orbax.checkpoint as ocp

    run_dir = Path(run_dir)
    step = latest_iteration(run_dir) if iteration is None else iteration
    if step is None:
        raise ValueError(f"{run_dir}: no complete checkpoint in {run_dir / CHECKPOINTS}")
    default = jax.config.jax_default_device  # None, a Device or a platform name
    if default is None or isinstance(default, str):
        default = jax.local_devices(backend=default)[0]
    device = jax.sharding.SingleDeviceSharding(default)

    def leaf(x):
        sharding = getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding or device)

    abstract = jax.tree.map(leaf, target)
    try:
        with _manager(run_dir, read_only=True) as mngr:
            state = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
    except Exception as e:  # orbax / tensorstore raise many types for a damaged store
        # their first sentence; what follows is a dump of the store's spec
        why = str(e).split(" See full TensorStore details")[0].strip().splitlines()
        why = why[0][:300] if why else ""
        raise ValueError(
            f"{run_dir}: checkpoint {step} ({run_dir / CHECKPOINTS / str(step)}) is corrupt "
            f"or incompatible with config.json ({type(e).__name__}: {why})"
        ) from None
    return state


class RunLock:
    """An exclusive lock on a run directory (`flock` on its `LOCK_FILE`), held while a
    process trains into it, so that a second process started on the same directory
    stops with a message instead of interleaving its metrics and checkpoints. The
    operating system releases it when the process ends, killed or not."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / LOCK_FILE
        self._file = None

    def __enter__(self) -> RunLock:
        try:
            import fcntl
        except ImportError:  # not a POSIX system: no lock
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            raise ValueError(
                f"{self.path.parent}: another process is training into this directory "
                f"({holder}); wait for it to end, or choose another --out"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {platform.node()}\n")
        f.flush()
        self._file = f
        return self

    def __exit__(self, *exc) -> None:
        if self._file is not None:
            self._file.close()  # releases the lock
            self._file = None


def abstract_state(config: TrainConfig):
    """Shapes and dtypes of the `TrainState` of a run of `config` (nothing computed)."""
    return jax.eval_shape(Stage.create(config).init, jax.random.key(0))


# ---------------------------------------------------------------- load_policy


def run_path(run_dir_or_name: str | os.PathLike) -> Path:
    """The directory of a run: `run_dir_or_name` itself if it exists, else the policy of
    that name that ships with jaxvrp (`shipped_policies()`); `ValueError` if neither."""
    path = Path(run_dir_or_name)
    if path.exists():
        return path
    name = str(run_dir_or_name)
    if name not in shipped_policies():
        raise ValueError(
            f"{name}: no such run directory, and no policy of that name ships with "
            f"jaxvrp (shipped: {', '.join(shipped_policies()) or 'none'})"
        )
    return SHIPPED / name


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    """A trained run, ready to play: what `load_run` gives."""

    path: Path  # the run directory (a shipped policy's inside the package)
    config: TrainConfig  # the run's config (its model variant resolved)
    env_config: EnvConfig  # the instances and buffers it was trained for (`stage_env`)
    model: PolicyModel  # its network, for `env_config`
    params: Any  # the latest complete checkpoint's parameters


def load_run(run_dir_or_name: str | os.PathLike) -> LoadedRun:
    """The latest complete checkpoint of a run directory of any stage, or of a policy
    that ships with jaxvrp by name, with its config and its `PolicyModel` (so callers
    need not rebuild the model). `ValueError` as `load_policy`."""
    path = run_path(run_dir_or_name)
    config = read_config(path)
    state = restore_checkpoint(path, abstract_state(config))
    model = PolicyModel.create(config.model, config.stage_env)
    return LoadedRun(path, config, config.stage_env, model, state.params)


def load_policy(run_dir_or_name: str | os.PathLike):
    """(env_config, params, apply) of the latest complete checkpoint of a run directory
    of any stage, or of a policy that ships with jaxvrp by name (`shipped_policies()`).
    `env_config` is the `EnvConfig` the policy was
    trained for (its buffers K1, K2 those of the trained k), `apply(params,
    observation) -> (logits [1+K2], value [])` the pure single-observation contract.
    Unpickles nothing; a missing, partial or incompatible directory raises
    `ValueError` naming what is wrong. `load_run` gives the model and config too."""
    run = load_run(run_dir_or_name)
    return run.env_config, run.params, run.model.apply
