"""The `jaxvrp` command line: `jaxvrp train ...`, `jaxvrp evaluate ...` and `jaxvrp plot ...`.

Every field of `TrainConfig` is an option (`--learning-rate 3e-4`), and so is every field
of its `EnvConfig` (`--num-customers 20`) and `ModelConfig` (`--model.embed-dim 64`);
`--help` on each command lists them all, and answers without importing JAX. The problem
size is spelt the same in every command: `--num-customers N`, `--num-vehicles M` (the
older `--env.X`, `--sizes` and `--vehicles` are still accepted, unlisted). Bad values stop
with a one-line message naming the option before anything is computed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import types
import typing
from pathlib import Path

# Options handled by name rather than generated from the config fields.
_SPECIAL = {"stage", "env", "model", "k1_range", "k2_range", "iterations", "seed"}
# `jaxvrp evaluate` options not named after their SweepConfig field: {field: (the option,
# older spellings still accepted but not listed)}; and the value names shown in the help.
_SWEEP_FLAGS = {
    "sizes": ("--num-customers", "--sizes"),
    "vehicles": ("--num-vehicles", "--vehicles"),
    "files": ("--file",),
    "labels": ("--label",),
}
_SWEEP_METAVARS = {"files": "PATH", "expert": "RUN", "labels": "NAME", "hindsight": "SECONDS",
                   "rolling_horizon": "SECONDS", "lookahead": "S:C", "views": "K1:K2"}  # fmt: skip
_KINDS = {int: "an integer", float: "a number", str: "a string"}


def integer(text: str) -> int:
    """argparse `type` of an integer option: its error says what was expected."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer; got {text!r}") from None


def number(text: str) -> float:
    """argparse `type` of a number option."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number; got {text!r}") from None


def attribute_docs(cls) -> dict[str, str]:
    """{field: text} of the `Attributes:` section of `cls`'s (Google-style) docstring,
    each entry's lines joined: the one source of a config field's help."""
    lines = (cls.__doc__ or "").splitlines()
    starts = [i for i, line in enumerate(lines) if line.strip() == "Attributes:"]
    if not starts:
        return {}
    out: dict[str, str] = {}
    indent, name = None, None
    for line in lines[starts[0] + 1 :]:
        if not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        indent = depth if indent is None else indent
        if depth < indent:
            break
        if depth == indent:
            name, _, text = line.strip().partition(":")
            out[name] = text.strip()
        elif name is not None:
            out[name] += " " + line.strip()
    return out


def _is_optional(hint) -> bool:
    return isinstance(hint, types.UnionType) and type(None) in typing.get_args(hint)


def _base(hint):
    if _is_optional(hint):
        return next(a for a in typing.get_args(hint) if a is not type(None))
    return hint


def _parser_for(hint):
    """(argparse kwargs, converter of the parsed strings) for a field's type."""
    optional, base = _is_optional(hint), _base(hint)

    def scalar(kind):
        def convert(text: str):
            if optional and text.lower() == "none":
                return None
            if kind is bool:
                if text.lower() in ("true", "1", "yes"):
                    return True
                if text.lower() in ("false", "0", "no"):
                    return False
                raise ValueError(f"expected true or false; got {text!r}")
            try:
                return kind(text)
            except ValueError:
                what = _KINDS.get(kind, kind.__name__) + (" or none" if optional else "")
                raise ValueError(f"expected {what}; got {text!r}") from None

        return convert

    if typing.get_origin(base) is tuple:
        args = typing.get_args(base)
        kind = args[0]
        nargs = "+" if len(args) == 2 and args[1] is Ellipsis else len(args)

        def convert_tuple(values):
            if optional and len(values) == 1 and values[0].lower() == "none":
                return None
            return tuple(scalar(kind)(v) for v in values)

        return {"nargs": nargs, "metavar": kind.__name__.upper()}, convert_tuple
    metavar = "{true,false}" if base is bool else base.__name__.upper()
    return {"metavar": metavar}, scalar(base)


def _choices() -> dict[tuple[str, str], tuple[str, ...]]:
    """The allowed values of the string fields that have a fixed set of them."""
    from jaxvrp.policy.config import MATMUL_DTYPES, VARIANTS
    from jaxvrp.train.config import BASELINES, DIVERGENCES, LR_SCHEDULES

    return {
        ("TrainConfig", "baseline"): BASELINES,
        ("TrainConfig", "divergence"): DIVERGENCES,
        ("TrainConfig", "lr_schedule"): LR_SCHEDULES,
        ("ModelConfig", "variant"): (*VARIANTS, "auto"),
        ("ModelConfig", "matmul_dtype"): MATMUL_DTYPES,
    }


def _add_fields(
    parser, cls, prefix: str, presets, skip=(), hidden_prefix: str | None = None, dest=None
) -> dict[str, tuple[str, object, str]]:
    """One option per dataclass field, its help the value in each preset (`presets`:
    {preset name: an instance of `cls}); returns {dest: (field name, converter, option)}.
    `hidden_prefix`: the option is also accepted, unlisted, with this prefix (an older
    spelling); `dest`: the prefix of the parsed names (default: `prefix`'s)."""
    hints = typing.get_type_hints(cls)
    group = parser.add_argument_group(
        f"{cls.__name__} fields" + (f" (--{prefix}*)" if prefix else "")
    )
    out, allowed = {}, _choices()
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        kwargs, convert = _parser_for(hints[f.name])
        choices = allowed.get((cls.__name__, f.name))
        if choices is not None:  # argparse names the allowed values on a bad one
            kwargs = {"choices": choices, "metavar": "{" + ",".join(choices) + "}"}
        flag = "--" + prefix + f.name.replace("_", "-")
        name = (prefix if dest is None else dest).replace(".", "__") + f.name
        values = {name: getattr(obj, f.name) for name, obj in presets.items()}
        if len(set(map(repr, values.values()))) == 1:
            text = f"default: {next(iter(values.values()))}"
        else:
            text = "default: " + ", ".join(f"{v} ({name})" for name, v in values.items())
        group.add_argument(flag, dest=name, default=None, help=text, **kwargs)
        if hidden_prefix is not None:
            old = "--" + hidden_prefix + f.name.replace("_", "-")
            group.add_argument(old, dest=name, default=None, help=argparse.SUPPRESS, **kwargs)
        out[name] = (f.name, convert, flag)
    return out


def _preset_text(presets, pick) -> str:
    """'A (cpu), B (paper)': a value of each preset."""
    return ", ".join(f"{pick(c)} ({name})" for name, c in presets.items())


def _train_parser(sub):
    from jaxvrp.env.config import EnvConfig
    from jaxvrp.policy.config import ModelConfig
    from jaxvrp.train.config import PRESETS, STAGES, TrainConfig

    p = sub.add_parser(
        "train",
        help="train a stage (expert, macopo, mapg)",
        description="Train one stage into a run directory (config, metrics, checkpoints). "
        "Presets give every field; the options below override single fields.",
    )
    presets = {name: TrainConfig.preset(name) for name in PRESETS}
    p.add_argument("--stage", required=True, choices=STAGES)
    p.add_argument(
        "--preset",
        default="cpu",
        choices=PRESETS,
        help="every field's value (default: cpu); model width "
        + _preset_text(presets, lambda c: c.model.embed_dim)
        + " (the shipped cpu-* policies are width 32: benchmarks/reproduce.sh's overrides)",
    )
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument(
        "--expert",
        type=Path,
        help="stage-1 run directory or shipped expert's name (macopo, init_from_expert)",
    )
    p.add_argument(
        "--iterations",
        type=integer,
        help="iterations of the stage (default: "
        + _preset_text(presets, lambda c: c.iterations)
        + ")",
    )
    p.add_argument("--k1-range", nargs=2, type=integer, metavar=("LO", "HI"),
                   help="k1 ~ U(LO, HI)")  # fmt: skip
    p.add_argument("--k2-range", nargs=2, type=integer, metavar=("LO", "HI"),
                   help="k2 ~ U(LO, HI)")  # fmt: skip
    p.add_argument(
        "--seed", type=integer, help="default: " + _preset_text(presets, lambda c: c.seed)
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--per-device-batch",
        type=integer,
        metavar="B",
        help="episodes per device and iteration: sets --batch-size to B x --num-devices",
    )
    group = p.add_argument_group(
        "multi-process runs (jax.distributed; one process per host, or per GPU)"
    )
    group.add_argument(
        "--distributed",
        action="store_true",
        help="join a multi-process run whose coordinator jax detects from the cluster "
        "(SLURM, Open MPI, ...); --num-devices defaults to every device of all processes",
    )
    group.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    group.add_argument("--num-processes", type=integer, metavar="P",
                       help="processes of the run")  # fmt: skip
    group.add_argument("--process-id", type=integer, metavar="I", help="this process, 0..P-1")
    envs = {k: c.env for k, c in presets.items()}
    fields = {
        "train": _add_fields(p, TrainConfig, "", presets, skip=_SPECIAL),
        "env": _add_fields(
            p, EnvConfig, "", envs, ("max_k1", "max_k2"), hidden_prefix="env.", dest="env."
        ),
        "model": _add_fields(p, ModelConfig, "model.", {k: c.model for k, c in presets.items()}),
    }
    p.set_defaults(handler=_train, fields=fields)


def _collect(args, fields) -> dict:
    """{field: value} of the options given; `fields`: {dest: (field, converter, option)}.
    A value that does not convert names its option."""
    out = {}
    for dest, (name, convert, flag) in fields.items():
        raw = getattr(args, dest)
        if raw is None:
            continue
        try:
            out[name] = convert(raw)
        except ValueError as e:
            raise ValueError(f"{flag}: {e}") from None
    return out


def _naming_the_option(error: ValueError, fields: dict[str, dict]) -> ValueError:
    """`error` of a config's check, its message led by the option of the field it names
    ("EnvConfig.num_vehicles must be ..." -> "--num-vehicles: EnvConfig.num_vehicles
    must be ..."); `fields`: {config class name: its fields, as `_collect` takes them}."""
    text = str(error)
    head = text.split(" ", 1)[0].rstrip(":")
    owner, _, field = head.rpartition(".")
    for cls, options in fields.items():
        for name, _convert, flag in options.values():
            if name == field and owner in ("", cls) and not text.startswith("--"):
                return ValueError(f"{flag}: {text}")
    return error


def config_from_args(args):
    """The `TrainConfig` the parsed `jaxvrp train` options describe; `ValueError` naming
    the option of a bad value."""
    from jaxvrp.train.config import TrainConfig

    base = TrainConfig.preset(args.preset, args.stage)
    f = args.fields
    every = {"TrainConfig": f["train"], "EnvConfig": f["env"], "ModelConfig": f["model"]}
    try:
        return _train_config(args, base)
    except ValueError as e:
        raise _naming_the_option(e, every) from None


def _train_config(args, base):
    from jaxvrp.env.config import EnvConfig

    overrides = _collect(args, args.fields["train"])
    env = _collect(args, args.fields["env"])
    model = _collect(args, args.fields["model"])
    if env:
        overrides["env"] = EnvConfig(**{**base.env.__dict__, **env})
    if model:
        overrides["model"] = dataclasses.replace(base.model, **model)
    for name in ("iterations", "seed"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    for name in ("k1_range", "k2_range"):
        if getattr(args, name) is not None:
            overrides[name] = tuple(getattr(args, name))
    per_device = getattr(args, "per_device_batch", None)
    if per_device is not None:
        if "batch_size" in overrides:
            raise ValueError("give --batch-size (global) or --per-device-batch, not both")
        if per_device < 1:
            raise ValueError(f"--per-device-batch must be >= 1; got {per_device}")
        devices = overrides.get("num_devices", base.num_devices)
        overrides["batch_size"] = per_device * devices
    return dataclasses.replace(base, **overrides)


def _start_processes(args) -> bool:
    """`jax.distributed.initialize` for `--distributed` / `--coordinator ...`; whether
    this is a multi-process run."""
    from jaxvrp import parallel

    explicit = [args.coordinator, args.num_processes, args.process_id]
    if not args.distributed and all(v is None for v in explicit):
        return False
    if args.distributed and any(v is not None for v in explicit):
        raise ValueError(
            "--distributed detects the cluster; give it or --coordinator / --num-processes "
            "/ --process-id, not both"
        )
    parallel.initialize(args.coordinator, args.num_processes, args.process_id)
    return True


def _train(args) -> int:
    import jax

    from jaxvrp.parallel import is_main_process, split_cpu_devices
    from jaxvrp.train.run import make_train

    config = config_from_args(args)
    if _start_processes(args):
        if args.num_devices is None:  # every device of every process
            batch = args.per_device_batch
            config = dataclasses.replace(
                config,
                num_devices=jax.device_count(),
                batch_size=config.batch_size if batch is None else batch * jax.device_count(),
            )
    elif config.num_devices > 1:
        split_cpu_devices(config.num_devices)
    trainer = make_train(config, args.expert)
    main = is_main_process()
    if main:
        env = config.env
        sizes = f"N={env.num_customers}, M={env.num_vehicles}"
        if env.mixed_sizes:
            sizes += f" buffers, n in {env.num_customers_range or (env.num_customers,) * 2}, " + (
                f"m = round(r n), r in {env.fleet_ratio_range}"
                if env.fleet_ratio_range is not None
                else f"m in {env.num_vehicles_range or (env.num_vehicles,) * 2}"
            )
        print(
            f"jaxvrp train: stage {config.stage}, preset {args.preset}, "
            f"{config.iterations} iterations of {config.batch_size} episodes "
            f"({sizes}, "
            f"k1 in {config.ks[0]}, k2 in {config.ks[1]}, model {trainer.config.model.variant}; "
            f"{config.num_devices} device(s) x {config.device_batch_size} episodes, "
            f"{jax.process_count()} process(es))",
            flush=True,
        )
    trainer.run(args.out, resume=args.resume, progress=not args.no_progress)
    out = args.out.resolve()
    if main:
        print(f"results in {out}: config.json, run.json, metrics.jsonl, checkpoints/", flush=True)
    return 0


def _view(text: str) -> tuple[int, int]:
    """A K1:K2 view."""
    try:
        k1, k2 = (int(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"views are K1:K2 pairs of ints; got {text!r}") from None
    return k1, k2


def _lookahead(text: str) -> tuple[int, int | None]:
    """An S:C lookahead setting (C an int or 'all')."""
    try:
        s, c = text.split(":")
        return int(s), None if c.strip().lower() == "all" else int(c)
    except ValueError:
        raise ValueError(
            f"--lookahead takes S:C, S scenarios and C candidates (an int or 'all'); got {text!r}"
        ) from None


def add_sweep_options(parser) -> dict[str, tuple[str, object, str]]:
    """One option per `SweepConfig` field, its help the field's entry in the class's
    Attributes and its default the field's; a bool that is on by default is turned off
    by `--no-NAME`. Returns {dest: (field, converter, option)}."""
    from jaxvrp.eval.config import SweepConfig

    hints = typing.get_type_hints(SweepConfig)
    docs = attribute_docs(SweepConfig)
    group = parser.add_argument_group("SweepConfig fields")
    out = {}
    for f in dataclasses.fields(SweepConfig):
        flag, *older = _SWEEP_FLAGS.get(f.name, ("--" + f.name.replace("_", "-"),))
        dest = "sweep__" + f.name
        text = docs[f.name]
        if f.default is not None and "default" not in text:
            shown = " ".join(map(str, f.default)) if isinstance(f.default, tuple) else f.default
            text += f" (default: {shown})"
        if hints[f.name] is bool and f.default is True:
            flag = "--no-" + f.name.replace("_", "-")
            group.add_argument(flag, dest=dest, action="store_const", const=False,
                               help=f"turn {f.name} off: {docs[f.name]}")  # fmt: skip
            out[dest] = (f.name, lambda v: v, flag)
            continue
        if f.name == "views":
            kwargs: dict = {"nargs": "+"}
            convert = lambda values: tuple(_view(v) for v in values)  # noqa: E731
        elif f.name == "lookahead":
            kwargs, convert = {}, _lookahead
        else:
            kwargs, convert = _parser_for(hints[f.name])
        if f.name in _SWEEP_METAVARS:
            kwargs["metavar"] = _SWEEP_METAVARS[f.name]
        group.add_argument(flag, dest=dest, default=None, help=text, **kwargs)
        for old in older:
            group.add_argument(old, dest=dest, default=None, help=argparse.SUPPRESS, **kwargs)
        out[dest] = (f.name, convert, flag)
    return out


def _evaluate_parser(sub):
    from jaxvrp.shipped import shipped_instances, shipped_policies

    p = sub.add_parser(
        "evaluate",
        help="k-sweep of trained runs against the baselines",
        description="The k-sweep: trained runs (directories or shipped names) on a fixed "
        "set of instances for every view of the grid (k1 = 1..M-1 at k2 = N; k2 up to N "
        "at k1 = M-1), with the FO expert, the heuristics and optionally the PyVRP "
        "hindsight reference on the same instances. Prints a summary; writes sweep.json, "
        "sweep.csv, sweep.md (every row) and the plots (Figs. 4 and 5, TV distance). "
        "Every field of SweepConfig is an option. Shipped instance files, by name: "
        + ", ".join(shipped_instances())
        + ".",
    )
    p.add_argument(
        "runs",
        nargs="+",
        help="run directories or shipped policy names: " + ", ".join(shipped_policies()),
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("evaluation"),
        help="output folder, which also keeps the PyVRP solves for a rerun (default: evaluation)",
    )
    p.set_defaults(handler=_evaluate, fields=add_sweep_options(p))


def sweep_config_from_args(args, fields=None):
    """The `SweepConfig` the parsed options of `add_sweep_options` (`fields`, default
    `args.fields`) describe; `ValueError` naming the option of a bad value."""
    from jaxvrp.eval.config import SweepConfig

    fields = args.fields if fields is None else fields
    try:
        return SweepConfig(**_collect(args, fields))
    except ValueError as e:
        raise _naming_the_option(e, {"SweepConfig": fields}) from None


def _evaluate(args) -> int:
    import time

    import jax

    from jaxvrp.eval.protocol import k_sweep
    from jaxvrp.eval.report import summary_table, write_sweep
    from jaxvrp.eval.results import EXPERT
    from jaxvrp.eval.runs import default_expert

    config = sweep_config_from_args(args)
    if config.num_devices > 1:
        from jaxvrp.parallel import check_device_count, split_cpu_devices

        split_cpu_devices(config.num_devices)
        check_device_count(config.num_devices)
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} is a file, not a folder")
    if config.hindsight is not None or config.rolling_horizon is not None:
        try:
            import pyvrp  # noqa: F401
        except ImportError:
            what = "hindsight" if config.hindsight is not None else "rolling_horizon"
            raise ValueError(f"{what} needs PyVRP: pip install 'jaxvrp[hindsight]'") from None
    if config.expert is None:
        expert = default_expert(args.runs[0])
        if expert is None:
            print("no FO expert found for the first run (--expert): no ratios, no TV distance")
        config = dataclasses.replace(config, expert=expert)
    if config.expert is not None:
        from jaxvrp.eval.runs import same_run

        for run in args.runs:
            if same_run(run, config.expert):
                print(f"{run} is the FO expert: its full view is the '{EXPERT}' row")
    if config.files is not None and config.vehicles is None:
        from jaxvrp.env.instance_files import file_fleet
        from jaxvrp.eval.protocol import FILE_FLEET

        for path in config.files:
            m = file_fleet(path)
            said = "the file's fleet" if m else f"the file states none: {FILE_FLEET}"
            print(f"{Path(path).stem}: {m or FILE_FLEET} vehicles ({said}; "
                  "--num-vehicles M to choose)")  # fmt: skip
    t0 = time.perf_counter()
    result = k_sweep(args.runs, config, cache_dir=args.out)
    recorded = dataclasses.asdict(config)
    if config.files is not None:  # one instance per file: sizes and instances do not apply
        recorded.update(instances=None, sizes=None)
    if config.views is not None:
        recorded["views"] = [f"{k1}:{k2}" for k1, k2 in config.views]
    settings = {
        "runs": [str(r) for r in args.runs],
        **{k: list(v) if isinstance(v, tuple) else v for k, v in recorded.items()},
        "labels": list(config.labels or [str(r) for r in args.runs]),
        "device": f"{jax.devices()[0].platform} x{jax.local_device_count()}",
        "seconds": time.perf_counter() - t0,
    }
    paths = write_sweep(result, args.out, settings)
    print(summary_table(result.rows))
    print(f"\nevery row (each view): {args.out / 'sweep.md'}")
    print(f"{settings['seconds']:.0f} s; wrote " + ", ".join(str(p) for p in paths))
    return 0


def _plot_parser(sub):
    p = sub.add_parser(
        "plot",
        help="plot training curves of run directories",
        description="Training curves from run directories: mean episode reward (MACOPO "
        "against MAPG: the paper's Fig. 2), beta1 (Fig. 3), the divergences and the "
        "expert's mass outside the PO action set.",
    )
    p.add_argument("runs", nargs="+", type=Path, help="run directories")
    p.add_argument("--out", type=Path, default=Path("."), help="folder for the PNG files")
    p.set_defaults(handler=_plot)


def _plot(args) -> int:
    from jaxvrp.train.plots import plot_runs

    for path in plot_runs(args.runs, args.out):
        print(f"wrote {path}")
    return 0


def _render_parser(sub):
    from jaxvrp.shipped import shipped_instances, shipped_policies

    p = sub.add_parser(
        "render",
        help="animate one episode (GIF or HTML)",
        description="One episode of a policy as an animation, a frame per decision and "
        "one for the end (the total reward): "
        "vehicles moving, customers appearing, served, late and expired, the acting "
        "vehicle's observed neighbourhood, the running reward. POLICY: a run directory, "
        "a shipped policy's name or a heuristic (random, nearest_feasible, "
        "earliest_due_feasible).",
    )
    p.add_argument("policy", help="run directory, shipped policy ("
                   + ", ".join(shipped_policies()) + ") or heuristic")  # fmt: skip
    p.add_argument("--file", type=Path, default=None, help="a Solomon or VRPLIB file, or a "
                   "shipped one by name (" + ", ".join(shipped_instances()) + ")")  # fmt: skip
    p.add_argument("--num-customers", type=integer, default=None, metavar="N",
                   help="N of a generated instance (default: the policy's, else 20)")  # fmt: skip
    p.add_argument("--num-vehicles", type=integer, default=None, metavar="M",
                   help="M (default: with --file the file's fleet, else the policy's, "
                   "else 4)")  # fmt: skip
    p.add_argument("--vehicles", type=integer, dest="num_vehicles", help=argparse.SUPPRESS)
    p.add_argument("--seed", type=integer, default=0, help="of the generated instance")
    p.add_argument("--k1", type=integer, default=None, help="vehicles observed (default M-1)")
    p.add_argument("--k2", type=integer, default=None,
                   help="customers observed (default min(20, N))")  # fmt: skip
    p.add_argument("--lookahead", default=None, metavar="S:C",
                   help="play the policy with lookahead: S futures, C candidates (or 'all') "
                   "at each decision (jaxvrp.make_lookahead_policy)")  # fmt: skip
    p.add_argument("--fps", type=number, default=2.0, help="frames (decisions) per second")
    p.add_argument("--out", type=Path, default=Path("episode.gif"), help=".gif or .html")
    p.set_defaults(handler=_render)


def _render(args) -> int:

    import jax

    from jaxvrp.env.animation import episode_frames, save_episode_animation
    from jaxvrp.env.config import EnvConfig
    from jaxvrp.env.dynamics import VRPTW
    from jaxvrp.env.heuristics import heuristic_policies
    from jaxvrp.env.rollout import rollout
    from jaxvrp.env.viewer import take_instance

    if args.out.suffix.lower() not in (".gif", ".html"):
        raise ValueError(f"--out must end in .gif or .html; got {args.out}")
    if args.fps <= 0:
        raise ValueError(f"--fps must be > 0; got {args.fps}")
    lookahead = None if args.lookahead is None else _lookahead(args.lookahead)
    heuristic = args.policy in heuristic_policies(EnvConfig(num_customers=2, num_vehicles=2))
    trained = None
    if not heuristic:
        from jaxvrp.train.checkpoint import read_config, run_path

        trained = read_config(run_path(args.policy)).env  # ValueError names a bad one
    if args.file is not None:
        from jaxvrp.env.instance_files import read_instance

        if args.num_customers is not None:
            raise ValueError("--num-customers is for generated instances; a file gives its own")
        if args.num_vehicles is not None and args.num_vehicles < 1:
            raise ValueError(f"--num-vehicles must be >= 1; got {args.num_vehicles}")
        try:
            config, instance = read_instance(args.file, args.num_vehicles)
        except ValueError as e:
            if args.num_vehicles is None and "states no fleet size" in str(e):
                raise ValueError(f"{e} (--num-vehicles M)") from None
            raise
        if args.num_vehicles is None:
            print(f"{args.file.stem}: {config.num_vehicles} vehicles (the file's fleet; "
                  "--num-vehicles M to choose)")  # fmt: skip
    else:
        base = trained if trained is not None else EnvConfig(num_customers=20, num_vehicles=4)
        n = args.num_customers if args.num_customers is not None else base.num_customers
        m = args.num_vehicles if args.num_vehicles is not None else base.num_vehicles
        config = base.at_size(n, m)
        instance = VRPTW(config).generate(jax.random.key(args.seed))
    n, m = config.num_customers, config.num_vehicles
    k1 = m - 1 if args.k1 is None else args.k1
    k2 = min(20, n) if args.k2 is None else args.k2
    if not 0 <= k1 <= m - 1:
        raise ValueError(f"--k1 must be in [0, {m - 1}] (M-1); got {k1}")
    if not 1 <= k2 <= n:
        raise ValueError(f"--k2 must be in [1, {n}] (N); got {k2}")
    env = VRPTW(config)
    if heuristic:
        policy, carry_of = heuristic_policies(config)[args.policy], (lambda s: None)
    else:
        from jaxvrp.eval.runs import load_for
        from jaxvrp.policy.model import ModelPolicy

        loaded = load_for(args.policy, config)
        record = lookahead is not None  # the lookahead ranks by the logits
        policy = ModelPolicy(loaded.model, loaded.params, greedy=True, record_logits=record)
        carry_of = policy.init_carry
    if lookahead is not None:
        from jaxvrp.eval.lookahead import LookaheadPolicy

        try:
            policy = LookaheadPolicy(env, policy, *lookahead)
        except ValueError as e:
            raise ValueError(f"--lookahead: {e}") from None
        carry_of = policy.init_carry
    state, timestep = env.init(instance, k1, k2)
    state, timestep = jax.tree.map(lambda x: x[None], (state, timestep))

    @jax.jit
    def play(key, state, timestep):
        return rollout(env, policy, key, state, timestep, carry_of(state),
                       record_observations=True)  # fmt: skip

    final, _, traj = play(jax.random.key(args.seed), state, timestep)
    frames = episode_frames(config, instance, take_instance(traj, 0), float(timestep.reward[0]))
    title = f"{args.policy}, N={n}, M={m}, k1={k1}, k2={k2}"
    if lookahead is not None:
        from jaxvrp.eval.lookahead import lookahead_label

        title = f"{args.policy} + {lookahead_label(*lookahead)}, N={n}, M={m}, k1={k1}, k2={k2}"
    path = save_episode_animation(args.out, config, instance, frames, fps=args.fps, title=title)
    total = float(final.total_reward[0])
    print(f"wrote {path} ({len(frames)} frames; total reward {total:g}): {title}")
    return 0


def enable_compilation_cache() -> None:
    """XLA's persistent compilation cache (`JAXVRP_COMPILATION_CACHE`, default
    ~/.cache/jaxvrp/xla; "off" disables it): a resumed or repeated run skips compiling."""
    where = os.environ.get("JAXVRP_COMPILATION_CACHE", str(Path.home() / ".cache/jaxvrp/xla"))
    if where.lower() == "off" or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def build_parser() -> argparse.ArgumentParser:
    from jaxvrp import __version__

    parser = argparse.ArgumentParser(
        prog="jaxvrp", description="Multi-vehicle routing under restricted observability."
    )
    parser.add_argument("--version", action="version", version=f"jaxvrp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)
    _evaluate_parser(sub)
    _plot_parser(sub)
    _render_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command in ("train", "evaluate"):
            enable_compilation_cache()
        return args.handler(args)
    except ValueError as e:
        print(f"jaxvrp {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FloatingPointError as e:  # a training run that diverged (Trainer.run)
        print(f"jaxvrp {args.command}: stopped: {e}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
