"""Reward against decision time: lookahead (`jaxvrp.make_lookahead_policy`) over the
earliest-due rule and over a learned expert, beside the greedy policies, the rolling
horizon and the hindsight plan, on the project's fixed instances.

Per setting (N:M) the 200 fixed instances of the rolling-horizon sweeps (seed 12345:
`benchmarks/results/scale/rolling-m5` and `rolling-m10`, whose per-instance rewards of
the rolling horizon at 0.02 s per re-plan, the greedy policies and the hindsight plan
are read from their `rewards.npz`, and checked: the rule and the expert are re-played
here and must score what the folder holds, instance by instance). Each lookahead
setting (base, S scenarios, C candidates, optional depth) is compiled once (timed
apart) and run over the instances in chunks of `--lanes` continuations; its time per
decision is the run's wall time over its decisions (batch stated: the chunk). Paired 95%
intervals against the rolling horizon and against the base. Results are written after
every setting (a rerun skips those done), with a table (`lookahead.md`) and the front
(`front_N{N}_M{M}.png`: reward against milliseconds per decision).

    python benchmarks/lookahead.py --settings 50:5 100:10 100:5 50:10 \\
        --scenarios 4 16 64 --candidates 2 4 all --out benchmarks/results/lookahead
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROLLING_SWEEPS, machine_info, matmul_peak, paired, stamp

from jaxvrp import VRPTW, EnvConfig, make_earliest_due_feasible
from jaxvrp.eval import fixed_instances, load_for, make_evaluator
from jaxvrp.eval.lookahead import LookaheadPolicy, lookahead_label
from jaxvrp.policy.model import ModelPolicy

ROOT = Path(__file__).resolve().parent
ANCHOR = [None]  # the matmul anchor of this invocation, written into every row it adds
# The best learned FO expert per setting with the full view (RESULTS.md, "The headline"),
# as shipped, with its label in the reference folder (`--expert NAME:LABEL` for another).
EXPERTS = {
    (50, 5): ("cpu-expert-m5", "fo-n50-m5"),
    (100, 10): ("cpu-expert-n100", "fo-n100-m10"),
    (100, 5): ("cpu-mixed-expert", "fo-mixed"),
    (50, 10): ("cpu-expert", "fo-n50-m10"),
}


def reference(n: int, m: int, expert_label: str) -> dict:
    folder = ROLLING_SWEEPS[m]
    data = np.load(folder / "rewards.npz")
    timings = json.loads((folder / "sweep.json").read_text())["timings"]
    tag = f"N={n}, M={m}"
    rh = next(t for t in timings if t["set"] == tag and t["method"] == "rolling_horizon")
    key = lambda method: f"{tag}|{method}|{m - 1}|{n}"  # noqa: E731
    return {
        "rolling": data[key("rolling_horizon")],
        "rolling_s_per_replan": rh["seconds_per_replan"],
        "rolling_replans": rh["replans"],
        "edd": data[key("earliest_due_feasible")],
        "expert": data[key(expert_label)],
        "hindsight": data[key("hindsight")],
        "folder": str(folder.relative_to(ROOT.parent)),
    }


def other_rolling(folder: Path, n: int, m: int) -> tuple[str, np.ndarray, float]:
    """(method, rewards [I], ms per re-plan) of the rolling horizon in a sweep folder."""
    tag = f"N={n}, M={m}"
    timings = json.loads((folder / "sweep.json").read_text())["timings"]
    rh = next(t for t in timings if t["set"] == tag and t["method"] == "rolling_horizon")
    rewards = np.load(folder / "rewards.npz")[f"{tag}|rolling_horizon|{m - 1}|{n}"]
    return f"rolling horizon ({rh['time_limit_s']:g} s)", rewards, 1000 * rh["seconds_per_replan"]


def run_setting(env, policy, instances, lanes_per_instance, lanes, seed=0):
    """(rewards [I], decisions, compile s, run s, chunk) of one policy on the instances."""
    num = int(instances.ready.shape[0])
    chunk = max(1, min(num, lanes // lanes_per_instance))
    run = make_evaluator(env, lambda _: policy, chunk=None if chunk >= num else chunk)
    n, m = env.config.num_customers, env.config.num_vehicles
    k1, k2 = jnp.full((num,), m - 1, jnp.int32), jnp.full((num,), n, jnp.int32)
    key = jax.random.key(seed)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(None, key, instances, k1, k2).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(None, key, instances, k1, k2))
    run_s = time.perf_counter() - t0
    return np.asarray(out["reward"]), int(np.sum(out["decisions"])), compile_s, run_s, chunk


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--settings", nargs="+", default=["50:5", "100:10", "100:5", "50:10"])
    p.add_argument("--instances", type=int, default=200)
    p.add_argument("--scenarios", nargs="*", type=int, default=[4, 16, 64])
    p.add_argument("--candidates", nargs="*", default=["2", "4", "all"])
    p.add_argument("--bases", nargs="*", default=["expert", "edd"], choices=["expert", "edd"])
    p.add_argument("--depth", type=int, default=None, help="continue for this many decisions")
    p.add_argument("--lanes", type=int, default=4096, help="continuations run at once")
    p.add_argument("--expert", default=None, metavar="NAME:LABEL",
                   help="the expert base: a shipped policy and its label in the reference "
                   "folder (default: the setting's best, EXPERTS)")  # fmt: skip
    p.add_argument("--out", type=Path, default=ROOT / "results/lookahead")
    p.add_argument("--rolling", nargs="*", type=Path, default=[],
                   help="more sweep folders with the rolling horizon on the same instances "
                   "(other time limits), each added as a row")  # fmt: skip
    args = p.parse_args(argv)
    if args.expert is not None and len(args.expert.split(":")) != 2:
        p.error(f"--expert must be NAME:LABEL (a shipped policy, its label), got {args.expert!r}")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "lookahead.json"
    results = json.loads(path.read_text()) if path.exists() else {"rows": []}
    anchor = ANCHOR[0] = matmul_peak(1024)  # this invocation's: every row keeps its run's
    results.update(machine=machine_info(), anchor_matmul_gflops=anchor)
    done = {(r["N"], r["M"], r["method"]) for r in results["rows"]}

    def save():
        results["stamp"] = stamp()
        path.write_text(json.dumps(results, indent=2))
        write_table(results, args.out)

    for text in args.settings:
        n, m = (int(x) for x in text.split(":"))
        shipped, label = args.expert.split(":") if args.expert else EXPERTS[(n, m)]
        base_cfg = EnvConfig().at_size(n, m)
        env = VRPTW(base_cfg)
        instances = fixed_instances(base_cfg, args.instances, 12345)
        ref = reference(n, m, label)
        num = args.instances
        rule = make_earliest_due_feasible(base_cfg)
        loaded = load_for(shipped, base_cfg)
        greedy = ModelPolicy(loaded.model, loaded.params, view="fo", greedy=True)
        bases = {"edd": ("earliest due", rule), "expert": (f"expert {shipped}", greedy)}
        # The greedy methods, re-played: the same instances as the reference folder.
        for name, (title, policy) in bases.items():
            rewards, decisions, c, r, chunk = run_setting(env, policy, instances, 1, 10**9)
            differ = int(np.sum(rewards != ref[name][:num]))
            folder_mean = ref[name][:num].mean()
            print(f"N={n} M={m} {title}: {rewards.mean():.2f}; the reference folder's "
                  f"{folder_mean:.2f}, {differ} of {num} instances differ", flush=True)  # fmt: skip
            if (n, m, title) not in done:
                results["rows"].append(
                    row(n, m, title, "greedy", rewards, decisions, c, r, num, ref)
                )
        references = [
            ("rolling horizon (0.02 s)", ref["rolling"], 1000 * ref["rolling_s_per_replan"]),
            ("hindsight", ref["hindsight"], None),
        ]
        references += [other_rolling(folder, n, m) for folder in args.rolling]
        for method, values, ms in references:
            if (n, m, method) not in done:
                r = row(n, m, method, "reference", values[:num], 0, 0, 0, num, ref)
                results["rows"].append({**r, "ms_per_decision": ms})
        save()
        for name in args.bases:
            title, base = bases[name]
            for s in args.scenarios:
                for c_text in args.candidates:
                    c = None if c_text == "all" else int(c_text)
                    method = f"{title} + {lookahead_label(s, c)}"
                    if args.depth is not None:
                        method += f", depth {args.depth}"
                    if (n, m, method) in done:
                        continue
                    policy = LookaheadPolicy(env, base, s, c, args.depth)
                    width = (n + 1) if c is None else c
                    rewards, decisions, comp, run_s, chunk = run_setting(
                        env, policy, instances, s * width, args.lanes
                    )
                    r = row(n, m, method, "lookahead", rewards, decisions, comp, run_s, chunk, ref)
                    r.update(base=name, base_method=title, scenarios=s, candidates=c,
                             depth=args.depth)  # fmt: skip
                    r["minus_base"] = minus_base(results, r)
                    results["rows"].append(r)
                    save()
                    d = r["minus_rolling"]
                    print(f"N={n} M={m} {method}: {r['mean']:.2f}, - RH {d[0]:+.2f} "
                          f"+- {d[1]:.2f}, - base {r['minus_base'][0]:+.2f} +- "
                          f"{r['minus_base'][1]:.2f}; {r['ms_per_decision']:.2f} ms/decision "
                          f"(chunk {chunk}), compile {comp:.0f} s", flush=True)  # fmt: skip
    save()
    return 0


def row(n, m, method, kind, rewards, decisions, compile_s, run_s, batch, ref) -> dict:
    num = len(rewards)
    mean, half = float(np.mean(rewards)), float(1.96 * np.std(rewards, ddof=1) / np.sqrt(num))
    return {
        "N": n, "M": m, "method": method, "kind": kind, "mean": mean, "ci95": half,
        "minus_rolling": paired(rewards, ref["rolling"][:num]),
        "decisions": decisions, "compile_s": compile_s, "run_s": run_s,
        "ms_per_decision": 1000 * run_s / decisions if decisions else None,
        "batch": batch, "instances": num, "reference": ref["folder"],
        "anchor_matmul_gflops": ANCHOR[0], "date_utc": stamp()["date_utc"],
        "rewards": [float(x) for x in rewards],
    }  # fmt: skip


def minus_base(results: dict, r: dict) -> tuple[float, float] | None:
    """A lookahead row's paired difference to its base played greedily here."""
    for g in results["rows"]:
        if (g["N"], g["M"], g["method"], g["kind"]) == (r["N"], r["M"], r["base_method"], "greedy"):
            return paired(r["rewards"], g["rewards"])
    return None


def write_table(results: dict, out: Path) -> None:
    for r in results["rows"]:
        if r["kind"] == "lookahead":
            r.setdefault("base_method", r["method"].split(" + ")[0])
            r["minus_base"] = minus_base(results, r)
    lines = [
        f"Measured {results['stamp']['date_utc']} at revision {results['stamp']['revision']} "
        f"on {results['stamp']['host']}; one process on both cores (XLA's threads); each "
        "row's run has its matmul anchor (GFLOP/s, same process) in lookahead.json. "
        "ms/decision: wall time of the run over its decisions, instances in chunks of "
        "`batch` (the rolling horizon: seconds per re-plan, one core per worker process). "
        "Paired 95% intervals.",
        "",
        "| N | M | method | reward | - rolling horizon (0.02 s) | - base | ms/decision | batch "
        "| compile s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results["rows"]:
        d = r["minus_rolling"]
        b = r.get("minus_base")
        ms = r["ms_per_decision"]
        lines.append(
            f"| {r['N']} | {r['M']} | {r['method']} | {r['mean']:.2f} +- {r['ci95']:.2f} | "
            f"{d[0]:+.2f} +- {d[1]:.2f} | {'' if b is None else f'{b[0]:+.2f} +- {b[1]:.2f}'} | "
            f"{'' if ms is None else f'{ms:.3g}'} | "
            f"{r['batch'] if r['kind'] != 'reference' else ''} | {r['compile_s']:.0f} |"
        )
    (out / "lookahead.md").write_text("\n".join(lines) + "\n")
    plot_fronts(results, out)


def plot_fronts(results: dict, out: Path) -> None:
    """One figure per setting: reward (95% CI) against ms per decision, log scale; the
    lookahead points labelled S/C, coloured by base; the hindsight plan as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    palette = iter(["tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:olive"] * 9)
    colours = {"earliest due": "tab:orange"}
    for n, m in sorted({(r["N"], r["M"]) for r in results["rows"]}):
        rows = [r for r in results["rows"] if (r["N"], r["M"]) == (n, m)]
        fig, ax = plt.subplots(figsize=(7.5, 4.8))
        seen = set()
        for r in rows:
            if r["ms_per_decision"] is None:
                ax.axhline(
                    r["mean"], color="grey", ls=":", lw=1, label=f"{r['method']} (clairvoyant)"
                )
                continue
            if r["kind"] == "lookahead":
                group = f"lookahead over {r['base_method']}"
                if r["base_method"] not in colours:
                    colours[r["base_method"]] = next(palette)
                colour, marker = colours[r["base_method"]], "o"
                text = f"{r['scenarios']}/{'all' if r['candidates'] is None else r['candidates']}"
                text += "" if r.get("depth") is None else f"/d{r['depth']}"
            elif r["kind"] == "greedy":
                group, colour, marker, text = r["method"], "black", "s", ""
            else:
                group, colour, marker, text = r["method"], "tab:red", "^", ""
            ax.errorbar(r["ms_per_decision"], r["mean"], yerr=r["ci95"], fmt=marker,
                        color=colour, ms=5, capsize=2,
                        label=None if group in seen else group)  # fmt: skip
            seen.add(group)
            if r["kind"] == "greedy":
                ax.annotate(r["method"], (r["ms_per_decision"], r["mean"]), fontsize=7,
                            xytext=(4, -10), textcoords="offset points")  # fmt: skip
            elif text:
                ax.annotate(text, (r["ms_per_decision"], r["mean"]), fontsize=7,
                            xytext=(4, 3), textcoords="offset points")  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel("ms per decision on this CPU (log scale); lookahead points: S/C")
        ax.set_ylabel(f"mean total reward, {rows[0]['instances']} instances")
        ax.set_title(f"N = {n}, M = {m}: reward against decision time")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / f"front_N{n}_M{m}.png", dpi=130)
        plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
