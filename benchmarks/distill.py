"""Imitation of a stronger guide (DAgger; `jaxvrp.train.imitation`): a greedy FO policy
fitted to the choices of lookahead over the shipped expert (expert iteration, labels
made in JAX) or of the rolling horizon (PyVRP in worker processes), round by round on
the states the current policy visits, then optionally policy-gradient training on top.

Per round: `--episodes` fresh instances (seed 1000 + round, never the evaluation's)
played by the current greedy student (round 0: the expert itself) with the teacher
labelling every decision (`LabellingPolicy`, mix 0: the student's states); the labels of
every round so far aggregated; the student fitted from its previous parameters
(`fit_labels`); then evaluated greedily on the 200 fixed instances of the rolling-horizon
sweeps (seed 12345), paired against the rolling horizon at 0.02 s, the expert and the
teacher. Labels per second are measured per round (compile apart). Each round's student
is saved as a run directory (`--runs`), so `jaxvrp evaluate` and `init_from` read it;
with `--rl-iterations` the last one is trained on by the expert's own recipe
(`TrainConfig.init_from`). Results after every round: distill.json, distill.md and
curve_N{N}_M{M}.png (the student's reward against the CPU minutes spent on labels).

    python benchmarks/distill.py --setting 50:5 --teacher lookahead:16:2 --rounds 3
    python benchmarks/distill.py --setting 50:5 --teacher rolling:0.02 --rounds 1 \\
        --episodes 64                                  # labels per second of the re-planner
    python benchmarks/distill.py --setting 50:5 --view po --k2 20 --teacher rolling:0.02

`--view po`: a PO student at (M-1, `--k2`), fitted on the acting vehicle's recorded
observations (`collect_labels(view="po")`), labelled by the rolling horizon restricted to
that view (`RollingHorizonPolicy(view="po")`: it plans on what the vehicle sees, so a
label is always a slot of the student's view); it starts from `--student` (default the
setting's expert, read on the PO view, as `init_from_expert` starts a PO actor) and is
paired against the rolling horizon at the same view.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import greedy_rewards, machine_info, matmul_peak, paired, rolling_rewards, stamp
from lookahead import EXPERTS, reference

from jaxvrp import VRPTW, EnvConfig, parallel
from jaxvrp.eval import fixed_instances, load_for
from jaxvrp.eval.lookahead import LookaheadPolicy, lookahead_label
from jaxvrp.eval.rolling import RollingHorizonPolicy
from jaxvrp.policy.model import ModelPolicy
from jaxvrp.train import Stage, make_train
from jaxvrp.train import checkpoint as ckpt
from jaxvrp.train.imitation import LabellingPolicy, collect_labels, fit_labels, merge_labels

ROOT = Path(__file__).resolve().parent
LOOKAHEAD_JSON = ROOT / "results/lookahead/lookahead.json"
LANES = 4096  # continuations at a time, as the lookahead benchmark


def teacher_of(text: str, env: VRPTW, expert_policy, workers: int, view: str, k2: int):
    """(policy, label, lanes per episode) of `lookahead:S:C` or `rolling:T` for a
    student of `view` (a PO student's re-planner sees the acting vehicle's view only)."""
    kind, *rest = text.split(":")
    if kind == "lookahead" and len(rest) == 2:
        if view == "po":
            raise ValueError("--view po takes a teacher of the same view: rolling:T")
        s, c = int(rest[0]), None if rest[1] == "all" else int(rest[1])
        width = env.config.num_customers + 1 if c is None else c
        return LookaheadPolicy(env, expert_policy, s, c), lookahead_label(s, c), s * width
    if kind == "rolling" and len(rest) == 1:
        t = float(rest[0])
        policy = RollingHorizonPolicy(env.config, view, t, workers=workers)
        at = "" if view == "fo" else f", k2 = {k2}"
        return policy, f"rolling horizon ({t:g} s{at})", 1
    raise ValueError(f"--teacher must be lookahead:S:C or rolling:T; got {text!r}")


def teacher_rewards(n: int, m: int, method: str, ref: dict) -> np.ndarray | None:
    """The teacher's rewards on the fixed instances, where a benchmark measured them."""
    if method.startswith("rolling horizon (0.02 s"):
        k2 = int(method.split("k2 = ")[1].rstrip(")")) if "k2 = " in method else n
        return rolling_rewards(n, m, k2)
    if not LOOKAHEAD_JSON.exists():
        return None
    rows = json.loads(LOOKAHEAD_JSON.read_text())["rows"]
    hit = [r for r in rows if (r["N"], r["M"], r["method"]) == (n, m, method)]
    return np.asarray(hit[0]["rewards"]) if hit else None


def save_student(out: Path, config, stage: Stage, params, info: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    ckpt.write_json_atomic(out / ckpt.CONFIG_FILE, config.to_json())
    ckpt.write_json_atomic(out / ckpt.RUN_FILE, json.dumps(ckpt.run_info(None) | info, indent=2))
    ckpt.save_checkpoint(out, stage.init(jax.random.key(0), params))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--setting", default="50:5", choices=[f"{n}:{m}" for n, m in EXPERTS])
    p.add_argument("--teacher", default="lookahead:16:2", help="lookahead:S:C or rolling:T")
    p.add_argument("--view", default="fo", choices=["fo", "po"],
                   help="the student's view: fo, or po at (M-1, --k2)")  # fmt: skip
    p.add_argument("--k2", type=int, default=20, help="the PO student's k2 (--view po)")
    p.add_argument("--student", help="the run to start from (default: the setting's expert)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=256, help="labelled episodes per round")
    p.add_argument("--epochs", type=int, default=8, help="passes over the labels per round")
    p.add_argument("--batch-episodes", type=int, default=16)
    p.add_argument("--learning-rate", type=float, default=1e-4)
    p.add_argument("--min-margin", type=float, default=0.0,
                   help="fit only labels the teacher preferred by at least this much")  # fmt: skip
    p.add_argument("--workers", type=int, default=2, help="PyVRP processes (rolling teacher)")
    p.add_argument("--rl-iterations", type=int, default=0, help="PG on top of the last round")
    p.add_argument("--instances", type=int, default=200)
    p.add_argument("--runs", type=Path, default=Path("runs/distill"))
    p.add_argument("--out", type=Path, default=ROOT / "results/distill")
    args = p.parse_args(argv)
    n, m = (int(x) for x in args.setting.split(":"))
    po = args.view == "po"
    if po and not 1 <= args.k2 <= n:
        p.error(f"--k2 must be in [1, {n}] (the setting's customers); got {args.k2}")
    if po and args.rl_iterations:
        p.error("--rl-iterations trains by the expert's (FO) recipe: --view fo only")
    parallel.split_cpu_devices(2)  # the expert's recipe (PG on top) runs on two
    shipped, label = EXPERTS[(n, m)]
    cfg = EnvConfig().at_size(n, m)
    env = VRPTW(cfg)
    k2 = args.k2 if po else n
    start = args.student or shipped
    loaded = load_for(start, cfg)
    expert = ModelPolicy(loaded.model, loaded.params, view="fo", greedy=True)
    teacher, teacher_label, lanes = teacher_of(
        args.teacher, env, expert, args.workers, args.view, k2
    )
    method = f"expert {shipped} + {teacher_label}" if "lookahead" in teacher_label else (
        teacher_label)  # fmt: skip
    chunk = max(1, min(args.episodes, LANES // lanes))
    ref = reference(n, m, label)
    num = args.instances
    fixed = fixed_instances(cfg, num, 12345)
    rh = rolling_rewards(n, m, k2)[:num]
    if po or args.student:  # the start's own greedy rewards at the student's view
        base = greedy_rewards(env, loaded.model, loaded.params, fixed, args.view, k2)
    else:
        base = ref["expert"][:num]
    taught = teacher_rewards(n, m, method, ref)
    name = f"n{n}-m{m}-{args.teacher.replace(':', '-')}"
    if po:
        name += f"-po{k2}"
    if args.student:
        name += f"-from-{Path(args.student).name}"
    options = (("lr", args.learning_rate, 1e-4), ("margin", args.min_margin, 0.0),
               ("ep", args.episodes, 256), ("epochs", args.epochs, 8))  # fmt: skip
    for flag, value, default in options:
        if value != default:
            name += f"-{flag}{value:g}"
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "distill.json"
    results = json.loads(path.read_text()) if path.exists() else {"runs": {}}
    results.update(machine=machine_info(), anchor_matmul_gflops=matmul_peak(1024))
    run = results["runs"].setdefault(name, {"setting": [n, m], "teacher": method, "rounds": []})
    run.update(episodes_per_round=args.episodes, epochs=args.epochs, chunk=chunk,
               learning_rate=args.learning_rate, min_margin=args.min_margin,
               expert=shipped, start=start, view=args.view, k2=k2,
               start_mean=float(base.mean()))  # fmt: skip
    train_cfg = ckpt.read_config(ckpt.run_path(start))
    stage = Stage.create(train_cfg)
    params, labels, label_s = loaded.params, None, 0.0
    finished = {x["round"] for x in run["rounds"]} >= set(range(args.rounds))
    last = args.runs / f"{name}-r{args.rounds - 1}"
    skip = finished and (last / ckpt.CONFIG_FILE).exists()  # every round done: on to PG
    if skip:
        print(f"=== {name}: rounds 0 to {args.rounds - 1} done ({last})", flush=True)
    for r in range(args.rounds if skip else 0, args.rounds):
        student = ModelPolicy(loaded.model, params, view=args.view, greedy=True)
        policy = LabellingPolicy(student, teacher)
        print(f"=== {name}, round {r}: labelling {args.episodes} episodes", flush=True)
        new, timing = collect_labels(
            env, policy, jax.random.key(r), fixed_instances(cfg, args.episodes, 1000 + r),
            view=args.view, k2=k2, chunk=chunk,
        )  # fmt: skip
        label_s += timing["seconds"]
        labels = new if labels is None else merge_labels(labels, new)
        t0 = time.perf_counter()
        params, history = fit_labels(
            loaded.model, params, labels, jax.random.key(100 + r), epochs=args.epochs,
            batch_episodes=min(args.batch_episodes, labels.num_episodes),
            learning_rate=args.learning_rate, min_margin=args.min_margin,
        )  # fmt: skip
        fit_s = time.perf_counter() - t0
        rewards = greedy_rewards(env, loaded.model, params, fixed, args.view, k2)
        save_student(args.runs / f"{name}-r{r}", train_cfg, stage, params,
                     {"distilled_from": start, "teacher": method, "round": r,
                      "view": args.view, "k2": k2})  # fmt: skip
        row = {
            "round": r, "labels": labels.num_labels, "labels_per_s": timing["labels_per_s"],
            "label_compile_s": timing["compile_s"], "label_minutes": label_s / 60,
            "outside_view": timing["outside"],
            "fit_s": fit_s, "fit": history[-1], "played_reward": float(new.reward.mean()),
            "margin_quantiles": np.quantile(
                new.margin[new.valid & np.isfinite(new.margin)], [0.1, 0.25, 0.5, 0.75, 0.9]
            ).tolist() if np.isfinite(new.margin[new.valid]).any() else None,
            "mean": float(rewards.mean()), "rewards": rewards.tolist(),
            "minus_rolling": paired(rewards, rh), "minus_expert": paired(rewards, base),
            "minus_teacher": None if taught is None else paired(rewards, taught[:num]),
            "stamp": stamp(),
        }  # fmt: skip
        run["rounds"] = [x for x in run["rounds"] if x["round"] != r] + [row]
        path.write_text(json.dumps(results, indent=1))
        write_outputs(results, args.out, ref, (n, m))
        print(f"    round {r}: {row['labels']} labels ({row['labels_per_s']:.0f}/s), greedy "
              f"{row['mean']:.2f}, - RH {row['minus_rolling'][0]:+.2f} +- "
              f"{row['minus_rolling'][1]:.2f}, - start {row['minus_expert'][0]:+.2f} +- "
              f"{row['minus_expert'][1]:.2f}", flush=True)  # fmt: skip
    if args.rl_iterations > 0 and args.rounds > 0:
        # PG on top of the last student, and (the control) as long from the expert itself
        starts = {"rl": last, "rl_control": ckpt.run_path(shipped)}
        for key, start in starts.items():
            if run.get(key, {}).get("iterations") == args.rl_iterations:
                continue
            rl_cfg = dataclasses.replace(
                train_cfg, init_from=str(start), iterations=args.rl_iterations
            )
            out = args.runs / f"{name}-{key.replace('_', '-')}{args.rl_iterations}"
            print(f"=== {out.name}: {args.rl_iterations} PG iterations from {start}", flush=True)
            t0 = time.perf_counter()
            make_train(rl_cfg).run(out, resume=(out / ckpt.CONFIG_FILE).exists())
            trained = load_for(str(out), cfg)
            rewards = greedy_rewards(env, trained.model, trained.params, fixed)
            run[key] = {
                "iterations": args.rl_iterations, "from": str(start),
                "seconds": time.perf_counter() - t0,
                "mean": float(rewards.mean()), "rewards": rewards.tolist(),
                "minus_rolling": paired(rewards, rh), "minus_expert": paired(rewards, base),
                "minus_teacher": None if taught is None else paired(rewards, taught[:num]),
                "stamp": stamp(),
            }  # fmt: skip
            path.write_text(json.dumps(results, indent=1))
            write_outputs(results, args.out, ref, (n, m))
            print(f"    {key}: {rewards.mean():.2f}", flush=True)
    return 0


def _fit(run: dict) -> str:
    text = f"lr {run['learning_rate']:g}, {run['epochs']} epochs"
    return text + (f", margin >= {run['min_margin']:g}" if run.get("min_margin") else "")


def _student(run: dict) -> str:
    view = run.get("view", "fo")
    at = "FO" if view == "fo" else f"PO, k2 = {run['k2']}"
    return f"{at}, from {run.get('start', run['expert'])}"


def _ci(d) -> str:
    return "" if d is None else f"{d[0]:+.2f} +- {d[1]:.2f}"


def write_outputs(results: dict, out: Path, ref: dict, setting) -> None:
    lines = [
        f"Measured on {results['machine'].get('cpu', '?')} (one process, XLA's threads). "
        "Greedy rewards at the student's view on the fixed instances (seed 12345), paired "
        "95% intervals; `- RH 0.02 s`: minus the rolling horizon at that view; `- start`: "
        "minus the policy the student started from (the expert, unless said); labels/s: "
        "the round's labelling without its compile.",
        "",
        "| setting | student | teacher | fit | round | labels | labels/s | label min "
        "| fit accuracy | reward | - RH 0.02 s | - start | - teacher |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in results["runs"].values():
        n, m = run["setting"]
        fit, who = _fit(run), _student(run)
        for r in sorted(run["rounds"], key=lambda x: x["round"]):
            lines.append(
                f"| N = {n}, M = {m} | {who} | {run['teacher']} | {fit} | {r['round']} | "
                f"{r['labels']} | "
                f"{r['labels_per_s']:.0f} | {r['label_minutes']:.1f} | "
                f"{r['fit']['accuracy']:.3f} | {r['mean']:.2f} | {_ci(r['minus_rolling'])} | "
                f"{_ci(r['minus_expert'])} | {_ci(r['minus_teacher'])} |"
            )
        for key, what in (("rl", "last round"), ("rl_control", "the expert (control)")):
            if key in run:
                r = run[key]
                lines.append(
                    f"| N = {n}, M = {m} | {who} | {run['teacher']} | {fit} | {what} + "
                    f"{r['iterations']} PG iterations | | | | | {r['mean']:.2f} | "
                    f"{_ci(r['minus_rolling'])} | "
                    f"{_ci(r['minus_expert'])} | {_ci(r['minus_teacher'])} |"
                )
    (out / "distill.md").write_text("\n".join(lines) + "\n")
    plot(results, out, ref, setting)


def plot(results: dict, out: Path, ref: dict, setting) -> None:
    """The student's reward per round against label minutes, at `setting` (N, M)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, m = setting
    runs = [  # the FO students: the reference lines are the full view's
        r for r in results["runs"].values()
        if tuple(r["setting"]) == (n, m) and r.get("view", "fo") == "fo"
    ]  # fmt: skip
    if runs:
        fig, ax = plt.subplots(figsize=(6.4, 4))
        for i, run in enumerate(runs):
            rs = sorted(run["rounds"], key=lambda x: x["round"])
            ax.plot([r["label_minutes"] for r in rs], [r["mean"] for r in rs], "o-",
                    color=f"C{i}", label=f"student of {run['teacher']} ({_fit(run)})")  # fmt: skip
        for value, what, style in ((ref["rolling"].mean(), "rolling horizon 0.02 s", "--"),
                                   (ref["expert"].mean(), "expert (greedy)", ":")):  # fmt: skip
            ax.axhline(value, color="k", ls=style, lw=1, label=what)
        teachers = {r["teacher"] for r in runs if "lookahead" in r["teacher"]}
        for j, method in enumerate(sorted(teachers)):
            values = teacher_rewards(n, m, method, ref)
            if values is not None:
                ax.axhline(values.mean(), color=f"C{j + 5}", ls="-.", lw=1, label=method)
        ax.set(xlabel="CPU minutes of labels (compile apart)", ylabel="greedy reward",
               title=f"Imitation, N = {n}, M = {m}")  # fmt: skip
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18))
        fig.savefig(out / f"curve_N{n}_M{m}.png", dpi=120, bbox_inches="tight")
        plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
