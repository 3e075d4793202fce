"""Dynamic requests: policies trained where half the customers are revealed during the
day (`EnvConfig.dynamic_ratio = 0.5`), against the rolling horizon, which plans only the
customers it knows, the earliest-due rule, and the hindsight plan (which knows every
request and every realised speed in advance: the ceiling, not a policy).

Per setting (N = 50, M = 5 and N = 100, M = 10):
- an expert: the A/B's expert recipe (benchmarks/baselines.py: the cpu preset, batch
  256, 2,100 iterations, cosine, two host devices) with `dynamic_ratio = 0.5`;
- MACOPO at k2 = 20 (k1 = M-1) guided by that expert: the A/B's MACOPO recipe
  (benchmarks/baselines.py: the cpu preset, 400 / 200 iterations) on the same dynamic
  instances;
- then one `jaxvrp evaluate` on the 200 fixed dynamic instances (seed 12345) at the full
  view and at k2 = 20: both runs, the static-trained shipped expert on the same dynamic
  instances (does training on dynamic requests matter?), the heuristics, the rolling
  horizon at 0.02 s a re-plan, the hindsight plan, and lookahead over every policy at the
  full view (S scenarios redraw the hidden customers: `jaxvrp.resample_unknown`).

Training runs go to `--runs` (kill-safe: a rerun resumes unfinished runs and skips
finished ones); each setting's sweep to `--out`/nN-mM (sweep.json, rewards.npz, sweep.md,
plots); after each setting, `--out`/dynamic.json and dynamic.md: every method minus the
rolling horizon at the same view, paired per instance with 95% intervals.

    python benchmarks/dynamic.py --settings 50:5       # about 1 hour on the 2-core host
    python benchmarks/dynamic.py --settings 100:10     # about 1 h 45 min
    python benchmarks/dynamic.py                       # both settings, about 3 hours
    python benchmarks/dynamic.py --settings 50:5 --reuse-sweep   # the hindsight alone

`--no-lookahead` leaves lookahead out of the sweep (most of its time). `--reuse-sweep`
trains nothing and keeps a setting's stored sweep (its policies' per-instance rewards
in rewards.npz): only the hindsight plan is solved (again); a hindsight row the stored
sweep holds (an older model) is left out of the summary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import jax
from baselines import GUIDE, K2_PO, recipe
from common import machine_info, markdown_table, paired, stamp

from jaxvrp import VRPTW, cli, heuristic_policies, parallel
from jaxvrp.eval.evaluator import make_evaluator
from jaxvrp.eval.grid import fixed_instances
from jaxvrp.eval.hindsight import cached_hindsight_reference
from jaxvrp.train import TrainConfig, make_train, read_metrics
from jaxvrp.train.checkpoint import read_config, run_path

ROOT = Path(__file__).resolve().parent
DYNAMIC_RATIO = 0.5
LOOKAHEAD = {(50, 5): "16:2", (100, 10): "4:2"}  # 9 / 5 ms a decision (lookahead.md)
ROLLING_S = 0.02
HINDSIGHT_S = {(50, 5): 4.0, (100, 10): 8.0}  # seconds of PyVRP per instance
SEED = 12345  # the sweep's instances (SweepConfig.seed)
HINDSIGHT = "hindsight"


def dynamic_recipe(stage: str, n: int, m: int, seed: int) -> TrainConfig:
    base = recipe(stage, n, m, seed, "critic", 1.0)
    return dataclasses.replace(base, env=dataclasses.replace(base.env, dynamic_ratio=DYNAMIC_RATIO))


def train(config: TrainConfig, out: Path, expert: Path | None) -> float:
    """Trains (or finishes) the run in `out`; returns its training wall minutes."""
    rows = read_metrics(out)
    if not rows or rows[-1]["iteration"] < config.iterations:  # iterations count from 1
        print(f"=== {out.name}: {config.iterations} iterations", flush=True)
        make_train(config, expert).run(out, resume=(out / "config.json").exists())
        rows = read_metrics(out)
    return sum(config.batch_size / r["chunk_instances_per_s"] for r in rows) / 60


def solve_hindsight(folder: Path, n: int, m: int, num: int) -> tuple[np.ndarray, dict]:
    """The hindsight plan's per-instance rewards [num] on the sweep's instances (cached
    in `folder`) and its facts; the instances are checked against the sweep's first."""
    config = dynamic_recipe("expert", n, m, 0).env
    instances = fixed_instances(config, num, SEED)
    with np.load(folder / "rewards.npz", allow_pickle=False) as data:
        stored = data[f"N={n}, M={m}|earliest_due_feasible|{m - 1}|{n}"]
    full = dataclasses.replace(config, max_k1=None, max_k2=None)
    edd = heuristic_policies(full)["earliest_due_feasible"]
    run = jax.jit(make_evaluator(VRPTW(full), lambda params: edd))
    k1, k2 = np.full(num, m - 1, np.int32), np.full(num, n, np.int32)
    mine = np.asarray(run(None, jax.random.key(SEED), instances, k1, k2)["reward"])
    if not np.allclose(mine, stored):
        raise RuntimeError(f"the instances of {folder} are not those of the sweep (EDD differs)")
    seconds = HINDSIGHT_S[(n, m)]
    cache = folder / f"hindsight_trips_I{num}_s{SEED}_t{seconds}.npz"
    out = cached_hindsight_reference(cache, config, instances, seconds, workers=2)
    facts = {
        "time_limit_s": seconds, "solver_s_per_instance": out["seconds_per_instance"],
        "infeasible_plans": int(np.sum(~out["feasible"])), "late": int(out["late"].sum()),
        "invalid": int(out["invalid"].sum()), "cached": bool(out.get("cached", False)),
        "trips_per_route": float(np.mean(trips_per_route(out["routes"]))),
    }  # fmt: skip
    return np.asarray(out["reward"]), facts


def trips_per_route(routes: np.ndarray) -> np.ndarray:
    """The trips of each route that serves a customer ([..., L] routes, 0 between trips)."""
    starts = (routes > 0) & (np.concatenate([np.zeros_like(routes[..., :1]), routes[..., :-1]],
                                            -1) == 0)  # fmt: skip
    count = starts.sum(-1).reshape(-1)
    return count[count > 0]


def ceiling_check(folder: Path, hindsight: np.ndarray) -> dict:
    """Is the hindsight plan a ceiling? It minus the best method of the sweep (the
    highest mean at any view), paired; and on how many instances some method of the
    sweep scores more than it."""
    with np.load(folder / "rewards.npz", allow_pickle=False) as data:
        rewards = {k: data[k] for k in data.files if k.split("|")[1] != HINDSIGHT}
    best = max(rewards, key=lambda k: rewards[k].mean())
    above = np.max(np.stack(list(rewards.values())), 0) > hindsight
    return {"best": best, "minus_best": paired(hindsight, rewards[best]),
            "instances_below_a_method": int(above.sum())}  # fmt: skip


def summarise(folder: Path, hindsight: np.ndarray) -> list[dict]:
    """Every method minus the rolling horizon at the same view, paired per instance; the
    hindsight plan (solved apart) at every view the rolling horizon ran."""
    rows = json.loads((folder / "sweep.json").read_text())["rows"]
    with np.load(folder / "rewards.npz", allow_pickle=False) as data:
        rewards = {tuple(k.rsplit("|", 3)): data[k] for k in data.files}
    rows = [r for r in rows if r["method"] != HINDSIGHT]  # a stored sweep's older model
    for r in [r for r in rows if r["method"] == "rolling_horizon"]:
        key = (r["set"], HINDSIGHT, str(r["k1"]), str(r["k2"]))
        rewards[key] = hindsight
        rows.append({"set": r["set"], "method": HINDSIGHT, "k1": r["k1"], "k2": r["k2"]})
    out = []
    for r in rows:
        key = (r["set"], r["method"], str(r["k1"]), str(r["k2"]))
        ref = rewards.get((r["set"], "rolling_horizon", str(r["k1"]), str(r["k2"])))
        own = r["method"] == "rolling_horizon"
        d = paired(rewards[key], ref) if ref is not None and not own else None
        out.append({
            "set": r["set"], "method": r["method"], "k1": r["k1"], "k2": r["k2"],
            "reward": float(rewards[key].mean()), "ci95": r.get("ci95"),
            "minus_rolling": d, "served": r.get("served"), "expired": r.get("expired"),
        })  # fmt: skip
    return out


def write_outputs(results: dict, out: Path) -> None:
    lines = [
        f"dynamic_ratio = {DYNAMIC_RATIO}; 200 fixed instances (seed 12345); greedy; paired 95% "
        f"intervals against the rolling horizon ({ROLLING_S} s a re-plan) at the same view; "
        f"measured on {results['machine'].get('cpu', '?')}.",
        "",
    ]
    table = []
    for setting in results["settings"].values():
        for r in setting["summary"]:
            d = r["minus_rolling"]
            table.append([
                r["set"], r["method"], f"({r['k1']}, {r['k2']})", f"{r['reward']:.2f}",
                "" if d is None else f"{d[0]:+.2f} +- {d[1]:.2f}",
            ])  # fmt: skip
    lines.append(markdown_table(["set", "method", "(k1, k2)", "reward", "- RH"], table))
    for text, setting in results["settings"].items():
        h = setting.get("hindsight")
        if h:
            d = h["minus_best"]
            lines += ["", (
                f"{text}: the hindsight plan ({h['time_limit_s']:g} s an instance, "
                f"{h['trips_per_route']:.2f} trips a route) minus the best method of the sweep "
                f"({h['best'].split('|')[1]} at ({h['best'].split('|')[2]}, "
                f"{h['best'].split('|')[3]})): {d[0]:+.2f} +- {d[1]:.2f}; some method scores "
                f"more than it on {h['instances_below_a_method']} of the instances."
            )]  # fmt: skip
    lines += ["", "Training (wall minutes, compile apart; runs may have shared the cores):", ""]
    runs = [[k, r["iterations"], f"{r['train_minutes']:.1f}"] for k, r in results["runs"].items()]
    lines.append(markdown_table(["run", "iterations", "train min"], runs))
    (out / "dynamic.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--settings", nargs="+", default=["50:5", "100:10"])
    p.add_argument("--seed", type=int, default=0, help="the expert's seed (MACOPO: seed + 1)")
    p.add_argument("--instances", type=int, default=200)
    p.add_argument("--runs", type=Path, default=Path("runs/dynamic"))
    p.add_argument("--out", type=Path, default=ROOT / "results/dynamic")
    p.add_argument("--no-lookahead", action="store_true", help="the sweep without lookahead")
    p.add_argument(
        "--reuse-sweep", action="store_true",
        help="keep each setting's stored sweep; solve only the hindsight plan",
    )  # fmt: skip
    args = p.parse_args(argv)
    parallel.split_cpu_devices(2)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "dynamic.json"
    results = json.loads(path.read_text()) if path.exists() else {"runs": {}, "settings": {}}
    results["machine"] = machine_info()
    for text in args.settings:
        n, m = (int(x) for x in text.split(":"))
        tag = f"n{n}-m{m}-d{DYNAMIC_RATIO:g}"
        expert = args.runs / f"expert-{tag}-s{args.seed}"
        macopo = args.runs / f"macopo-k{K2_PO}-{tag}-s{args.seed + 1}"
        folder = args.out / f"n{n}-m{m}"
        setting = results["settings"].get(text, {})
        if not args.reuse_sweep:
            for run, stage, guide in ((expert, "expert", None), (macopo, "macopo", expert)):
                seed = args.seed if stage == "expert" else args.seed + 1
                config = dynamic_recipe(stage, n, m, seed)
                minutes = train(config, run, guide)
                results["runs"][run.name] = {
                    "iterations": config.iterations, "train_minutes": minutes,
                }  # fmt: skip
            static = GUIDE[(n, m)]  # the setting's shipped (static) expert
            assert read_config(run_path(static)).env.dynamic_ratio == 0.0
            t0 = time.perf_counter()
            cli.main([
                "evaluate", str(expert), str(macopo), static,
                "--label", "dynamic expert", f"dynamic macopo-k{K2_PO}",
                f"static expert ({static})",
                "--sizes", str(n), "--vehicles", str(m), "--instances", str(args.instances),
                "--views", f"{m - 1}:{n}", f"{m - 1}:{K2_PO}",
                "--rolling-horizon", str(ROLLING_S), "--rolling-k2", str(K2_PO),
                "--workers", "2", "--out", str(folder),
                *([] if args.no_lookahead else ["--lookahead", LOOKAHEAD[(n, m)]]),
            ])  # fmt: skip
            setting = {"sweep_s": time.perf_counter() - t0, "stamp": stamp()}
        t0 = time.perf_counter()
        hindsight, facts = solve_hindsight(folder, n, m, args.instances)
        facts.update(ceiling_check(folder, hindsight), s=time.perf_counter() - t0)
        setting.update(summary=summarise(folder, hindsight), hindsight=facts)
        results["settings"][text] = setting
        path.write_text(json.dumps(results, indent=1))
        write_outputs(results, args.out)
        print((args.out / "dynamic.md").read_text(), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
