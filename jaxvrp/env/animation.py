"""Animations of one episode: a frame per decision, as an animated GIF or a
self-contained HTML page.

`episode_frames` turns one recorded episode (a `rollout` trajectory of one instance,
recorded with `record_observations=True`) into `Frame`s: at each live decision, the
clock, the acting vehicle, every vehicle's position (at its node, or part-way along the
leg it is driving, `jaxvrp.env.viewer.episode_schedule`), every customer's state as a
dispatcher would see it then, the acting vehicle's observed neighbourhood (its k2
customers and k1 vehicles) and the reward so far. `save_episode_animation` draws them
(matplotlib): customers coloured by state, vehicles as triangles, the acting one ringed,
lines to what it observes, the clock and the running reward in the title.

Customer states in a frame at time t (display states, from the schedule): "hidden"
(revealed after t), "pending" (known, no vehicle sent yet, due >= t), "served" / "late"
(an earlier decision sent a vehicle there, arriving on time / late), "expired" (no
vehicle sent and due < t).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.viewer import (
    OUTCOME_LATE,
    OUTCOME_SERVED,
    _numpy_instance,
    _require_matplotlib,
    _vehicle_colours,
    episode_schedule,
)

STATES = ("hidden", "pending", "served", "late", "expired")
_STATE_COLOURS = {
    "hidden": "#d9d9d9",
    "pending": "#1f77b4",
    "served": "#2ca02c",
    "late": "#ff7f0e",
    "expired": "#d62728",
}


@dataclasses.dataclass(frozen=True)
class Frame:
    """The episode at one live decision (before it is taken)."""

    step: int  # the decision's index in the trajectory
    time: float  # minutes
    vehicle: int  # the acting vehicle
    vehicle_xy: np.ndarray  # [M, 2] km: every vehicle's position at `time`
    states: tuple[str, ...]  # [N] each customer's display state (module docstring)
    observed_customers: tuple[int, ...]  # node ids (1..N) the acting vehicle observes
    observed_vehicles: tuple[int, ...]  # ids of the other vehicles it observes
    action: int  # the node it chose
    reward: float  # the total reward so far (`initial_reward` included)


def episode_frames(
    config: EnvConfig, instance: Any, trajectory_one: Any, initial_reward: float = 0.0
) -> list[Frame]:
    """One `Frame` per live decision of one recorded episode (fields [T]; record the
    rollout with `record_observations=True`). `initial_reward`: what `init` already
    gave (its timestep's reward, e.g. customers expired before the first decision)."""
    if getattr(trajectory_one, "observation", None) is None:
        raise ValueError(
            "episode_frames needs the observations: record the rollout with "
            "record_observations=True"
        )
    inst = _numpy_instance(instance)
    legs = episode_schedule(config, instance, trajectory_one)
    node_xy = np.concatenate([inst["depot_xy"][None], inst["customer_xy"]], axis=0)
    obs = trajectory_one.observation
    nodes = np.asarray(obs.customer_nodes)
    mask = np.asarray(obs.action_mask)[:, 1:]
    vehicle_ids = np.asarray(obs.vehicle_ids)
    vehicle_mask = np.asarray(obs.vehicle_mask)
    rewards = np.asarray(trajectory_one.reward, np.float64)
    n, m = config.num_customers, config.num_vehicles
    frames = []
    last = {}  # vehicle -> its latest leg so far
    visited = {}  # customer node -> the outcome of the visit decided so far
    for leg in legs:
        t = leg.depart
        xy = np.repeat(node_xy[:1], m, axis=0)
        for v, g in last.items():
            if t >= g.arrival or g.arrival <= g.depart:
                xy[v] = node_xy[g.to_node]
            else:  # on its way
                f = (t - g.depart) / (g.arrival - g.depart)
                xy[v] = node_xy[g.from_node] + f * (node_xy[g.to_node] - node_xy[g.from_node])
        states = []
        for j in range(1, n + 1):
            if j in visited:
                states.append("served" if visited[j] == OUTCOME_SERVED else "late")
            elif inst["reveal"][j - 1] > t:
                states.append("hidden")
            elif inst["due"][j - 1] < t:
                states.append("expired")
            else:
                states.append("pending")
        s = leg.step
        frames.append(
            Frame(
                step=s,
                time=float(t),
                vehicle=leg.vehicle,
                vehicle_xy=xy,
                states=tuple(states),
                observed_customers=tuple(int(x) for x in nodes[s][mask[s]]),
                observed_vehicles=tuple(int(x) for x in vehicle_ids[s][vehicle_mask[s]]),
                action=leg.action,
                reward=float(initial_reward + rewards[:s].sum()),
            )
        )
        last[leg.vehicle] = leg  # this decision counts from the next frame on
        if leg.outcome in (OUTCOME_SERVED, OUTCOME_LATE):
            visited[leg.to_node] = leg.outcome
    return frames


def save_episode_animation(
    path: str | Path,
    config: EnvConfig,
    instance: Any,
    frames: list[Frame],
    *,
    fps: float = 2.0,
    title: str | None = None,
) -> Path:
    """Writes the frames as an animated GIF (`.gif`) or a self-contained HTML page
    (`.html`, the frames embedded, with play controls). Returns `path`."""
    path = Path(path)
    if path.suffix.lower() not in (".gif", ".html"):
        raise ValueError(f"the animation is written as .gif or .html; got {path.name!r}")
    if not frames:
        raise ValueError("no frames: the episode has no live decision")
    _require_matplotlib()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    inst = _numpy_instance(instance)
    xy, depot = inst["customer_xy"], inst["depot_xy"]
    node_xy = np.concatenate([depot[None], xy], axis=0)
    colours = _vehicle_colours(config.num_vehicles)
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=90)
    span = float(max(np.ptp(node_xy[:, 0]), np.ptp(node_xy[:, 1]), 1.0))
    pad = 0.06 * span

    def draw(k: int):
        f = frames[k]
        ax.clear()
        ax.set_xlim(node_xy[:, 0].min() - pad, node_xy[:, 0].max() + pad)
        ax.set_ylim(node_xy[:, 1].min() - pad, node_xy[:, 1].max() + pad)
        ax.set_aspect("equal")
        me = f.vehicle_xy[f.vehicle]
        for j in f.observed_customers:
            ax.plot(*zip(me, xy[j - 1], strict=True), color="#bbbbbb", lw=0.8, zorder=1)
        for v in f.observed_vehicles:
            ax.plot(*zip(me, f.vehicle_xy[v], strict=True), ":", color="#888888", lw=0.8)
        states = np.asarray(f.states)
        for state in STATES:
            here = states == state
            if here.any():
                ax.scatter(xy[here, 0], xy[here, 1], s=40, c=_STATE_COLOURS[state],
                           label=state, zorder=3, edgecolors="white", linewidths=0.5)  # fmt: skip
        ax.scatter(*depot, marker="s", s=90, c="black", label="depot", zorder=4)
        for v, p in enumerate(f.vehicle_xy):
            edge = "black" if v == f.vehicle else "none"
            ax.scatter(*p, marker="^", s=80, color=colours[v], zorder=5, edgecolors=edge,
                       linewidths=1.5)  # fmt: skip
        head = f"t = {f.time:.0f} min, vehicle {f.vehicle} decides -> node {f.action}"
        ax.set_title(
            (f"{title}\n" if title else "") + f"{head}   reward so far {f.reward:g}", fontsize=9
        )
        ax.legend(fontsize=7, loc="upper right")

    anim = FuncAnimation(fig, draw, frames=len(frames), interval=1000 / fps)
    if path.suffix.lower() == ".gif":
        anim.save(path, writer=PillowWriter(fps=fps))
    else:
        path.write_text(anim.to_jshtml(fps=fps, embed_frames=True))
    plt.close(fig)
    return path
