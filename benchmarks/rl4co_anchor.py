"""PyTorch anchor for the training-throughput target: RL4CO's AttentionModel on CVRPTW.

The anchor: RL4CO's `AttentionModel` (3 self-attention encoder layers, embedding width
128, 8 heads, batch norm, 512 feed-forward; the single-query pointer decoder) on
`CVRPTWEnv` with `--num-loc` 50 customers, trained by REINFORCE at batch `--batch` 512
with the "exponential" baseline (RL4CO's `ExponentialBaseline`, beta 0.8: a moving average
of the batch's mean reward, which needs no extra network and no extra rollout; no critic,
no expert), Adam at lr 1e-4 (RL4CO's default), torch's CPU build, no gradient clipping.

What is timed, one full training step as RL4CO's `REINFORCE.shared_step` + Lightning's
optimisation do it, without Lightning's Trainer: `env.reset(batch)`, the policy's sampling
rollout over the whole batch with gradients (`phase="train"`, `decode_type="sampling"`),
the loss (`calculate_loss`, with the baseline), `loss.backward()` and `optimizer.step()`.
Each step gets a fresh batch of instances from the env's generator, drawn outside the
timed region (RL4CO draws a whole epoch's data set up front). The first `--warmup` steps
are reported apart (first_step_s: the first); of the `--steps` steady steps after them,
the best and the median count: instances per second = batch / seconds per step. The
forward rollout alone (no grad, sampling) is timed too, for reference, as is the episode
length (decoding steps until every instance of the batch is done).

torch and rl4co are no dependencies of jaxvrp: this script makes (or reuses) its own
virtual environment (`--venv`, default ~/.cache/jaxvrp-bench/torch-venv) with
`torch==2.13.0` (the CPU build on this host) and `rl4co==0.7.0`, then runs itself there
with `--worker` to do the timing. Neither process imports jax. Threads: torch's default
(`torch.get_num_threads()`, the physical cores: 2 on this host) unless `--threads`.

    python benchmarks/rl4co_anchor.py                 # writes results/rl4co_anchor.{json,md}
    python benchmarks/rl4co_anchor.py --steps 3 --warmup 1

The last line of stdout is one JSON object with the results.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, cpu_facts, markdown_table, write_results

NAME = "rl4co_anchor"
REQUIREMENTS = ["torch==2.13.0", "rl4co==0.7.0"]
DEFAULT_VENV = Path.home() / ".cache" / "jaxvrp-bench" / "torch-venv"
MARKER = ".jaxvrp-bench.json"  # in the venv: what was installed there
EMBED_DIM, ENCODER_LAYERS, HEADS = 128, 3, 8
LR = 1e-4
BASELINE = "exponential"


def _log(msg: str) -> None:
    print(f"[rl4co_anchor] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- venv setup


def ensure_venv(venv: Path) -> dict:
    """Creates the venv and installs REQUIREMENTS unless its marker says they are there.
    pip's output goes to stderr. Returns {path, reused, setup_s (this run), made_in_s
    (the setup time when the venv was made)}."""
    python = venv / "bin" / "python"
    marker = venv / MARKER
    if python.exists() and marker.exists():
        try:
            made = json.loads(marker.read_text())
            if made.get("requirements") == REQUIREMENTS:
                return {
                    "path": str(venv),
                    "reused": True,
                    "setup_s": 0.0,
                    "made_in_s": made["setup_s"],
                }
        except (OSError, ValueError, KeyError):
            pass
    _log(f"setting up {venv} with {' '.join(REQUIREMENTS)} (takes minutes)")
    t0 = time.perf_counter()
    venv.parent.mkdir(parents=True, exist_ok=True)
    base = getattr(sys, "_base_executable", None) or sys.executable
    subprocess.run([base, "-m", "venv", str(venv)], check=True, stdout=sys.stderr)
    pip = [str(python), "-m", "pip", "install", "--disable-pip-version-check"]
    subprocess.run([*pip, *REQUIREMENTS], check=True, stdout=sys.stderr)
    setup_s = time.perf_counter() - t0
    marker.write_text(json.dumps({"requirements": REQUIREMENTS, "setup_s": setup_s}))
    _log(f"venv ready in {setup_s:.0f} s")
    return {"path": str(venv), "reused": False, "setup_s": setup_s, "made_in_s": setup_s}


# ---------------------------------------------------------------------------- the worker


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("torch", "rl4co", "tensordict", "torchrl", "lightning", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def worker(args) -> dict:
    """Times the anchor in this process (the torch venv). Returns the results dict."""
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from rl4co.envs import CVRPTWEnv
    from rl4co.models import AttentionModel

    torch.manual_seed(args.seed)
    env = CVRPTWEnv(generator_params={"num_loc": args.num_loc})
    model = AttentionModel(
        env,
        baseline=BASELINE,
        batch_size=args.batch,
        policy_kwargs={
            "embed_dim": EMBED_DIM,
            "num_encoder_layers": ENCODER_LAYERS,
            "num_heads": HEADS,
        },
    )
    policy = model.policy
    model.train()
    optimizer = torch.optim.Adam(policy.parameters(), lr=LR)
    num_params = sum(p.numel() for p in policy.parameters())

    def draw():
        return env.generator(batch_size=[args.batch])

    def train_step(batch):
        td = env.reset(batch)
        out = policy(td, env, phase="train", decode_type="sampling")
        out = model.calculate_loss(td, batch, out)
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        optimizer.step()
        return out

    def timed_train():
        batch = draw()
        t0, c0 = time.perf_counter(), time.process_time()
        out = train_step(batch)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        return dt, cpu, int(out["actions"].shape[-1]), float(out["reward"].mean())

    load_start = os.getloadavg()
    warm, steady, cpu_s, steps_per_episode, rewards = [], [], [], [], []
    for i in range(args.warmup):
        dt, _, ep, _ = timed_train()
        warm.append(dt)
        _log(f"warm-up step {i + 1}/{args.warmup}: {dt:.2f} s, {ep} decoding steps")
    for i in range(args.steps):
        dt, cpu, ep, reward = timed_train()
        steady.append(dt)
        cpu_s.append(cpu)
        steps_per_episode.append(ep)
        rewards.append(reward)
        _log(f"step {i + 1}/{args.steps}: {dt:.2f} s ({cpu:.2f} CPU s), {ep} decoding steps")

    forward = []
    with torch.no_grad():
        for _ in range(args.forward_repeats):
            td = env.reset(draw())
            t0 = time.perf_counter()
            policy(td, env, phase="train", decode_type="sampling")
            forward.append(time.perf_counter() - t0)
    _log(f"forward (no grad): {', '.join(f'{t:.2f}' for t in forward)} s")
    load_end = os.getloadavg()

    best, median = min(steady), statistics.median(steady)
    return {
        "anchor": "rl4co AttentionModel, CVRPTW, REINFORCE",
        "baseline": f"{BASELINE} (ExponentialBaseline, beta 0.8)",
        "optimizer": f"Adam lr {LR}",
        "batch": args.batch,
        "num_loc": args.num_loc,
        "embed_dim": EMBED_DIM,
        "num_encoder_layers": ENCODER_LAYERS,
        "num_heads": HEADS,
        "num_params": num_params,
        "check_solution": bool(env.check_solution),
        "seed": args.seed,
        "warmup_steps": args.warmup,
        "timed_steps": args.steps,
        "instances_per_s": args.batch / best,
        "instances_per_s_median": args.batch / median,
        "step_s_best": best,
        "step_s_median": median,
        "step_s_all": steady,
        # CPU seconds this process used per steady step: / step_s = cores it got
        "step_cpu_s_all": cpu_s,
        "first_step_s": warm[0] if warm else None,
        "warmup_s_all": warm,
        "forward_s": min(forward) if forward else None,
        "forward_s_all": forward,
        "forward_instances_per_s": args.batch / min(forward) if forward else None,
        "episode_steps": statistics.median(steps_per_episode),
        "episode_steps_all": steps_per_episode,
        "mean_reward_all": rewards,
        "versions": _versions(),
        "torch_cuda": torch.version.cuda,
        "threads": torch.get_num_threads(),
        "interop_threads": torch.get_num_interop_threads(),
        "threads_set": args.threads,
        **cpu_facts(),
        "loadavg_start": load_start,
        "loadavg_end": load_end,
        "thread_env": {
            k: os.environ[k] for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS") if k in os.environ
        },
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


# ---------------------------------------------------------------------------- main


def table(res: dict) -> str:
    v = res["versions"]
    headers = [
        "anchor",
        "batch",
        "N",
        "threads",
        "first step s",
        "best step s",
        "median step s",
        "inst/s (best)",
        "inst/s (median)",
        "forward s",
        "episode steps",
    ]
    row = [
        f"AM {res['num_encoder_layers']}x{res['embed_dim']}/{res['num_heads']}h, "
        f"{res['baseline'].split()[0]} baseline",
        res["batch"],
        res["num_loc"],
        res["threads"],
        res["first_step_s"] if res["first_step_s"] is not None else "-",
        res["step_s_best"],
        res["step_s_median"],
        res["instances_per_s"],
        res["instances_per_s_median"],
        res["forward_s"] if res["forward_s"] is not None else "-",
        res["episode_steps"],
    ]
    return (
        markdown_table(headers, [row])
        + f"\n\ntorch {v['torch']} (cuda: {res['torch_cuda']}), rl4co {v['rl4co']}, "
        f"tensordict {v['tensordict']}, torchrl {v['torchrl']}; {res['cpu']}, "
        f"{res['threads']} torch threads; {res['date']}; best of {res['timed_steps']} steps "
        f"after {res['warmup_steps']} warm-up."
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--venv", type=Path, default=DEFAULT_VENV, help="torch venv (made if absent)")
    p.add_argument("--steps", type=int, default=5, help="timed steady training steps")
    p.add_argument("--warmup", type=int, default=2, help="warm-up training steps, reported apart")
    p.add_argument("--forward-repeats", type=int, default=2, help="no-grad rollouts timed")
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--num-loc", type=int, default=50, help="customers")
    p.add_argument(
        "--threads", type=int, default=None, help="torch.set_num_threads (default: torch's own)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.steps < 1:
        p.error("--steps must be at least 1")

    if args.worker:
        real_stdout, sys.stdout = sys.stdout, sys.stderr  # library chatter off the JSON line
        res = worker(args)
        print(json.dumps(res), file=real_stdout, flush=True)
        return

    venv = ensure_venv(args.venv.expanduser().resolve())
    cmd = [str(Path(venv["path"]) / "bin" / "python"), str(Path(__file__).resolve()), "--worker"]
    for flag in ("steps", "warmup", "forward_repeats", "batch", "num_loc", "threads", "seed"):
        value = getattr(args, flag)
        if value is not None:
            cmd += [f"--{flag.replace('_', '-')}", str(value)]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True, check=False)
    if proc.returncode != 0:
        sys.exit(f"rl4co_anchor worker failed (rc {proc.returncode}); see stderr above")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["venv"] = venv
    md = table(res)
    path = write_results(NAME, res, md, args.out)
    print(md)
    print(f"\nwrote {path}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
