"""Training runs: `make_train(config)` builds a stage and checks everything it needs
before any compute; `Trainer.run(out_dir)` runs it in jitted chunks of iterations,
appends metrics, saves checkpoints at chunk boundaries and resumes from the latest
complete one.

Resuming is exact: the whole `TrainState` (PRNG key included) is checkpointed, and the
chunks of a resumed run fall on the same iteration boundaries as those of an
uninterrupted run (multiples of `chunk_iterations`), so both run the same compiled
programs on the same inputs and end with bit-identical parameters (on the same number of
devices; a resume on another count plays the same episodes, equal up to rounding).

In a multi-process run (`jaxvrp.parallel.initialize`) every process runs the same
chunks on its own devices' part of the batch; only process 0 writes the config, the
metrics, TensorBoard events and the progress bar, and the checkpoints go through orbax's
multi-host save (every process takes part, process 0 writes the replicated state once).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxvrp import parallel
from jaxvrp.policy.config import ModelConfig
from jaxvrp.policy.model import PolicyModel
from jaxvrp.train import checkpoint as ckpt
from jaxvrp.train.config import TrainConfig
from jaxvrp.train.stages import Stage, TrainState

# Shown on the progress bar, in this order, when the stage reports them.
PROGRESS_FIELDS = ("reward", "loss", "kl", "beta1")


@dataclasses.dataclass
class Trainer:
    """A checked, ready-to-run training stage."""

    config: TrainConfig  # the model's variant resolved
    stage: Stage
    expert_params: Any = None  # the frozen expert (MACOPO) or the initial parameters
    expert_dir: Path | None = None
    expert_iteration: int | None = None  # the expert checkpoint loaded
    init_params: Any = None  # the parameters of `config.init_from`, if set
    init_dir: Path | None = None
    init_iteration: int | None = None  # its checkpoint loaded

    def init_state(self) -> TrainState:
        """The state before iteration 0, from `config.seed` (and the parameters it starts
        from: the expert's with `init_from_expert`, those of `init_from`)."""
        init_params = self.expert_params if self.config.init_from_expert else self.init_params
        return self.stage.init(jax.random.key(self.config.seed), init_params)

    def chunk_fn(self) -> Callable:
        """`chunk(state, expert_params, length) -> (state, metrics [length])`, jitted
        with the state donated (`Stage.jit_chunk`)."""
        return self.stage.jit_chunk(donate=True)

    def train_fn(self) -> Callable[[jax.Array], tuple[TrainState, dict[str, jax.Array]]]:
        """The whole run as one pure function, `train(key) -> (state, metrics)`: the state
        from `key` (`Stage.init`, as `init_state` does from `config.seed`), then
        `config.iterations` iterations of the same body the chunks run
        (`Stage.run_chunk`), in one `lax.scan`; metrics [iterations, ...]. No files, no
        progress: jit it, or vmap it over keys to train several seeds in one program."""
        _check_one_device(self.config)
        stage, iterations = self.stage, self.config.iterations
        init_params = self.expert_params if self.config.init_from_expert else self.init_params
        expert = self.expert_params if self.config.stage == "macopo" else None

        def train(key: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
            return stage.run_chunk(stage.init(key, init_params), expert, iterations)

        return train

    def schedule(self, start: int) -> list[int]:
        """Chunk lengths from iteration `start` to the end, on multiples of
        `chunk_iterations` (the same boundaries whatever the start)."""
        c, total = self.config.chunk_iterations, self.config.iterations
        out, it = [], start
        while it < total:
            n = min(c - it % c, total - it)
            out.append(n)
            it += n
        return out

    def run(
        self, out_dir: str | os.PathLike, resume: bool = False, progress: bool = True
    ) -> TrainState:
        """Trains into `out_dir` (created), or continues the run there with `resume`.
        Returns the final state. The directory is locked while the run lasts (a second
        process on it stops with `ValueError`); a chunk whose loss, gradient or
        parameters are not finite stops the run with `FloatingPointError` before its
        metrics or a checkpoint are written (`_check_finite`)."""
        out = Path(out_dir)
        if not parallel.is_main_process():
            return self._run(out, resume, progress)
        if out.exists() and not out.is_dir():
            raise ValueError(f"{out}: not a directory (--out must name a run directory)")
        with ckpt.RunLock(out):
            return self._run(out, resume, progress)

    def _run(self, out: Path, resume: bool, progress: bool) -> TrainState:
        main = parallel.is_main_process()
        state = self.stage.replicate(self._prepare(out, resume))
        expert = self.expert_params if self.config.stage == "macopo" else None
        expert = self.stage.replicate(expert)
        start = int(state.iteration)
        lengths = self.schedule(start)
        if resume and main and start > 0:  # restored from a checkpoint
            todo = f"iterations {start + 1}-{self.config.iterations} to run" if lengths else (
                "nothing left to run")  # fmt: skip
            print(f"jaxvrp: {out}: resuming at iteration {start} ({todo})", file=sys.stderr,
                  flush=True)  # fmt: skip
        bar = _progress(self.config, start, progress and main)
        writer = _tensorboard(out) if main else None
        chunk = self.chunk_fn()
        compiled: dict[int, Any] = {}
        every = self.config.checkpoint_every
        try:
            for i, length in enumerate(lengths):
                if length not in compiled:
                    t0 = time.perf_counter()
                    compiled[length] = chunk.lower(state, expert, length).compile()
                    _log(
                        bar,
                        f"compiled a chunk of {length} iterations in "
                        f"{time.perf_counter() - t0:.1f} s",
                    )
                t0 = time.perf_counter()
                # `state` is donated: the name is rebound to the new state at once.
                state, metrics = compiled[length](state, expert)
                metrics = jax.device_get(metrics)
                seconds = time.perf_counter() - t0
                _check_finite(out, metrics, state, int(state.iteration) - length)
                rows = self._rows(metrics, int(state.iteration), length, seconds)
                if main:
                    _append_metrics(out, rows, writer)
                end = int(state.iteration)
                last = i == len(lengths) - 1
                if last or (end // self.config.chunk_iterations) % every == 0:
                    ckpt.save_checkpoint(out, state)
                if bar is not None:
                    bar.update(length)
                    bar.set_postfix(
                        {k: f"{rows[-1][k]:.3g}" for k in PROGRESS_FIELDS if k in rows[-1]}
                    )
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
        return state

    # ------------------------------------------------------------------ internals

    def _prepare(self, out: Path, resume: bool) -> TrainState:
        """Creates or checks the run directory; the state to start from. Every process
        checks the directory before any writes it (the same checks on the same files,
        so all raise or none does); process 0 writes."""
        config_path = out / ckpt.CONFIG_FILE
        exists = config_path.exists()
        parallel.barrier("jaxvrp:checked-run-dir")
        if exists:
            if not resume:
                raise ValueError(
                    f"{out} already holds a run ({ckpt.CONFIG_FILE}); pass --resume to "
                    "continue it, or choose another --out"
                )
            stored = ckpt.read_config(out)
            # The device count only splits the same episodes: a run may go on on
            # another count.
            ignore = ("iterations", "num_devices")
            diff = ckpt.config_differences(stored, self.config, ignore=ignore)
            if diff:
                raise ValueError(
                    f"{out} holds another run's config: it differs in {', '.join(diff)}"
                )
            self._check_same_expert(out)
            step = ckpt.latest_iteration(out)
            if step is not None and step > self.config.iterations:
                raise ValueError(
                    f"{out} has a checkpoint at iteration {step}, past the "
                    f"{self.config.iterations} iterations asked for: pass --iterations >= {step}"
                )
            if step is not None:
                state, step = self._restore_for_resume(out)
            else:
                state = self.init_state()
            rewrite = stored != self.config
            self._write_once(lambda: self._resume_files(out, rewrite, step or 0))
            return state
        self._write_once(lambda: self._start_files(out))
        return self.init_state()

    def _restore_for_resume(self, out: Path) -> tuple[TrainState, int]:
        """The newest checkpoint of `out` that restores, and its iteration. Newer ones
        that do not (a truncated or deleted array file, shapes that disagree with
        config.json) are moved to `damaged-checkpoints/` and named on stderr, and the
        run goes on from the newest good one (its later metric rows are recomputed);
        `ValueError` naming each if none restores."""
        target = jax.eval_shape(self.init_state)
        state, step, damaged = ckpt.restore_newest_readable(out, target)
        if state is None:
            raise ValueError(
                f"{out}: no checkpoint can be restored: " + "; ".join(str(e) for e in damaged)
            )
        if damaged:
            # every process read the same files; process 0 moves the damaged ones
            bad = [s for s in ckpt.complete_iterations(out) if s > step]
            moved = []
            if parallel.is_main_process():
                moved = [str(ckpt.set_aside(out, s)) for s in bad]
            parallel.barrier("jaxvrp:damaged-checkpoints")
            print(
                f"jaxvrp: {out}: checkpoint(s) {', '.join(map(str, bad))} could not be read "
                f"({damaged[0]}); resuming from checkpoint {step}; the damaged ones were "
                f"moved to {', '.join(moved) or out / ckpt.DAMAGED}",
                file=sys.stderr,
                flush=True,
            )
        return state, step

    def _write_once(self, write) -> None:
        """`write()` on process 0; every process then stops if it failed (a process
        that raised alone would leave the others waiting)."""
        error = None
        if parallel.is_main_process():
            try:
                write()
            except OSError as e:
                error = e
        parallel.raise_together(error, "write the run directory")

    def _start_files(self, out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        ckpt.write_json_atomic(out / ckpt.CONFIG_FILE, self.config.to_json())
        expert = None if self.expert_dir is None else str(self.expert_dir)
        info = ckpt.run_info(expert, self.expert_iteration)
        if self.init_dir is not None:
            info |= {
                "init_from": str(self.init_dir.resolve()),
                "init_iteration": self.init_iteration,
            }
        ckpt.write_json_atomic(out / ckpt.RUN_FILE, json.dumps(info, indent=2))
        _truncate_metrics(out, 0)

    def _resume_files(self, out: Path, rewrite_config: bool, step: int) -> None:
        if rewrite_config:  # iterations extended, or another device count
            ckpt.write_json_atomic(out / ckpt.CONFIG_FILE, self.config.to_json())
        _truncate_metrics(out, step)

    def _check_same_expert(self, out: Path) -> None:
        """A resumed run with an expert (stage 2, or `init_from_expert`) must see the same
        expert checkpoint as before, which its `run.json` names: a missing or unreadable
        `run.json` is an error there (the check cannot be skipped)."""
        if self.expert_dir is None:
            return
        path = out / ckpt.RUN_FILE
        try:
            info = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(
                f"{path}: missing or unreadable ({type(e).__name__}), so the expert this run "
                "was trained against is unknown; restore the file (it names expert_dir and "
                "expert_iteration) or start a new run"
            ) from None
        if not isinstance(info, dict) or "expert_dir" not in info:
            raise ValueError(f"{path}: names no expert_dir; restore the file or start a new run")
        mine = str(self.expert_dir.resolve())
        before = (info.get("expert_dir"), info.get("expert_iteration"))
        if before != (mine, self.expert_iteration):
            raise ValueError(
                f"{out} was trained against expert {before[0]} (checkpoint {before[1]}); "
                f"this run has {mine} (checkpoint {self.expert_iteration})"
            )

    def _rows(self, metrics: dict, end: int, length: int, seconds: float) -> list[dict]:
        cfg = self.config
        rows = []
        for j in range(length):
            it = end - length + j + 1
            row = {"iteration": it, "epoch": it / cfg.iterations_per_epoch}
            row["instances"] = it * cfg.batch_size
            row |= {k: float(np.asarray(v)[j]) for k, v in metrics.items()}
            row["chunk_instances_per_s"] = length * cfg.batch_size / seconds
            rows.append(row)
        return rows


def make_train(config: TrainConfig, expert_dir: str | os.PathLike | None = None) -> Trainer:
    """A `Trainer` for `config`, everything checked before any compute: stage 2 loads
    the frozen expert from `expert_dir` (a stage-1 run directory or the name of a shipped
    expert, its latest complete checkpoint) and checks it matches (N, M, the rest of the
    instance distribution, the model); with `config.init_from` the parameters to start
    from are loaded and checked too; `ValueError` names what is wrong."""
    config = dataclasses.replace(config, model=config.model.resolved())
    trainer = _trainer(config, expert_dir)
    if config.init_from is None:
        return trainer
    start = ckpt.load_run(config.init_from)
    if not same_parameters(start.config.model, config.model):
        raise ValueError(
            f"init_from {config.init_from}: its model ({start.config.model}) differs from "
            f"this run's ({config.model}); a run starts only from parameters of its own model"
        )
    iteration = ckpt.latest_iteration(start.path)
    return dataclasses.replace(
        trainer, init_params=start.params, init_dir=start.path, init_iteration=iteration
    )


def make_train_fn(
    config: TrainConfig, expert_dir: str | os.PathLike | None = None
) -> Callable[[jax.Array], tuple[TrainState, dict[str, jax.Array]]]:
    """Training as one pure function, in the PureJaxRL form: `train = make_train_fn(config)`,
    then `jax.jit(train)(key) -> (train_state, metrics)`, metrics a dict of arrays
    [iterations]; `jax.jit(jax.vmap(train))(keys)` trains one run per key in one
    compiled program (a leading seed axis on everything). Nothing is written, logged or
    checkpointed (`make_train(config).run(dir)` does that, in chunks of the same
    iteration body). `train(jax.random.key(config.seed))` plays the run that
    `Trainer.run` plays; checks and the expert (`expert_dir`) as `make_train`;
    `config.num_devices` must be 1."""
    _check_one_device(config)
    return make_train(config, expert_dir).train_fn()


def _check_one_device(config: TrainConfig) -> None:
    if config.num_devices != 1:
        raise ValueError(
            f"num_devices must be 1 for the pure train function (got {config.num_devices}): "
            "vmap it over seeds, or use Trainer.run to split one run's episodes over devices"
        )


def same_parameters(a: ModelConfig, b: ModelConfig) -> bool:
    """The two model configs hold the same parameters (they differ at most in
    `depot_guard`, a mask on the outputs)."""
    return dataclasses.replace(a, depot_guard=b.depot_guard) == b


def _trainer(config: TrainConfig, expert_dir: str | os.PathLike | None) -> Trainer:
    """`make_train` without `init_from`: the stage and its expert, checked."""
    parallel.check_device_count(config.num_devices)
    needs_expert = config.stage == "macopo" or config.init_from_expert
    if not needs_expert:
        if expert_dir is not None:
            raise ValueError(
                f"an expert (--expert) is only used by stage 'macopo' or with "
                f"init_from_expert; stage {config.stage!r} takes none"
            )
        return Trainer(config, Stage.create(config))
    if expert_dir is None:
        raise ValueError(
            f"stage {config.stage!r} needs the expert's run directory (--expert DIR, a "
            "stage 'expert' run)"
        )
    expert_dir = Path(expert_dir)
    if not expert_dir.exists() and str(expert_dir) in ckpt.shipped_policies():
        expert_dir = ckpt.SHIPPED / str(expert_dir)  # a shipped expert, by name
    expert_config = ckpt.read_config(expert_dir)
    if expert_config.stage != "expert":
        raise ValueError(
            f"{expert_dir} is a stage {expert_config.stage!r} run, not an expert (stage 1) run"
        )
    env_diff = [
        f
        for f in ckpt.config_differences(expert_config, config, ignore=())
        if f.startswith("env.") and f not in ("env.max_k1", "env.max_k2")
    ]
    if env_diff:
        raise ValueError(
            f"expert {expert_dir} was trained on other instances: {', '.join(env_diff)} "
            f"differ (expert: N={expert_config.env.num_customers}, "
            f"M={expert_config.env.num_vehicles}; this run: N={config.env.num_customers}, "
            f"M={config.env.num_vehicles})"
        )
    if not same_parameters(expert_config.model, config.model):
        diff = [
            f.name
            for f in dataclasses.fields(config.model)
            if getattr(expert_config.model, f.name) != getattr(config.model, f.name)
        ]
        raise ValueError(
            f"expert {expert_dir} has another model config ({', '.join(diff)} differ: "
            f"expert {expert_config.model}, this run {config.model}); stage 2 uses the "
            "expert's architecture"
        )
    expert_model = PolicyModel.create(expert_config.model, expert_config.stage_env)
    step = ckpt.latest_iteration(expert_dir)
    expert_state = ckpt.restore_checkpoint(expert_dir, ckpt.abstract_state(expert_config), step)
    stage = Stage.create(config, expert_model)
    return Trainer(config, stage, expert_state.params, expert_dir, step)


# ---------------------------------------------------------------- files and progress


def _check_finite(out: Path, metrics: dict, state: TrainState, start: int) -> None:
    """`FloatingPointError` naming the first iteration (after `start`) and metric of a
    chunk where the loss, the gradient norm or any other metric is not finite, or where
    the parameters after it are not. Called before the chunk's metrics and checkpoint are
    written, so the run directory keeps its last good checkpoint as the latest."""
    import jax.numpy as jnp

    problem = None
    for name in ("loss", "grad_norm", *sorted(metrics)):
        values = np.asarray(metrics.get(name, ()), dtype=np.float64).reshape(-1)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            problem = f"iteration {start + int(bad[0]) + 1}: {name} is {values[bad[0]]}"
            break
    if problem is None:
        finite = jax.tree.map(lambda x: jnp.all(jnp.isfinite(x)), state.params)
        if all(bool(v) for v in jax.tree.leaves(finite)):
            return
        problem = (
            f"iteration {int(state.iteration)}: the parameters are not finite after the "
            f"chunk from iteration {start + 1}"
        )
    latest = ckpt.latest_iteration(out)
    where = "none yet" if latest is None else f"iteration {latest}"
    raise FloatingPointError(
        f"{out}: {problem} (not finite). The run stopped: nothing of this chunk was "
        f"written, and its latest checkpoint ({where}) is kept (--resume repeats from "
        "there; a smaller learning rate or max_grad_norm usually helps, in a new run)."
    )


def _append_metrics(out: Path, rows: list[dict], writer) -> None:
    with open(out / ckpt.METRICS_FILE, "a") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())
    if writer is not None:
        for row in rows:
            for k, v in row.items():
                if k != "iteration":
                    writer.add_scalar(k, v, row["iteration"])


def _truncate_metrics(out: Path, iteration: int) -> None:
    """Keeps the metric rows up to `iteration` (those after the checkpoint a run resumes
    from are recomputed), dropping lines that do not parse (a half-written last line).
    TensorBoard events are not rewritten: a resumed run logs those iterations again."""
    path = out / ckpt.METRICS_FILE
    if not path.exists():
        return
    kept = [row for row in read_metrics(out) if row.get("iteration", 0) <= iteration]
    ckpt.write_json_atomic(path, "".join(json.dumps(row) + "\n" for row in kept))


def read_metrics(run_dir: str | os.PathLike) -> list[dict]:
    """The metric rows of a run directory, in order; lines that do not parse (a
    half-written last line) are skipped."""
    path = Path(run_dir) / ckpt.METRICS_FILE
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _progress(config: TrainConfig, start: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(
        total=config.iterations,
        initial=start,
        desc=f"train {config.stage}",
        unit="it",
        dynamic_ncols=True,
        file=sys.stderr,
    )


def _log(bar, msg: str) -> None:
    if bar is not None:
        bar.write(msg, file=sys.stderr)


def _tensorboard(out: Path):
    """A TensorBoard writer when the optional `tensorboard` extra is installed."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tensorboard"))
