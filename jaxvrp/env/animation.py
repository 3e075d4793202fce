"""Animations of one episode: a frame per decision and one for its end, as an animated
GIF or a self-contained HTML page.

`episode_frames` turns one recorded episode (a `rollout` trajectory of one instance,
recorded with `record_observations=True`) into `Frame`s: at each live decision, the
clock, the acting vehicle, every vehicle's position (at its node, or part-way along the
leg it is driving, `jaxvrp.env.viewer.episode_schedule`), every customer's state as a
dispatcher would see it then, the acting vehicle's observed neighbourhood (its k2
customers and k1 vehicles) and the reward so far; then, once the episode has ended, a
final frame: every vehicle where its last decision took it, every customer's outcome and
the episode's total reward (the last decision's reward and the end's expiries included,
as `State.total_reward`). `save_episode_animation` draws them (matplotlib): customers
coloured by state, vehicles as triangles, the acting one ringed, lines to what it
observes, `frame_caption` (the clock, the decision, the running reward) in the title.
The HTML page is written here, not by matplotlib: the frames as PNG data URIs, plain
Unicode buttons, no script, style or font from the network, so it plays offline.

Customer states in a frame at time t (display states, from the schedule): "hidden"
(revealed after t), "pending" (known, no vehicle sent yet, due >= t), "served" / "late"
(an earlier decision sent a vehicle there, arriving on time / late), "expired" (no
vehicle sent and due < t).
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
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
    """The episode at one live decision (before it is taken), or at its end (`final`:
    no acting vehicle, `vehicle` and `action` -1, nothing observed)."""

    step: int  # the decision's index in the trajectory (final: the number of decisions)
    time: float  # minutes
    vehicle: int  # the acting vehicle
    vehicle_xy: np.ndarray  # [M, 2] km: every vehicle's position at `time`
    states: tuple[str, ...]  # [N] each customer's display state (module docstring)
    observed_customers: tuple[int, ...]  # node ids (1..N) the acting vehicle observes
    observed_vehicles: tuple[int, ...]  # ids of the other vehicles it observes
    action: int  # the node it chose
    reward: float  # the total reward so far (`initial_reward` included; final: the total)
    final: bool = False  # the end of the episode, after its last decision


def frame_caption(frame: Frame) -> str:
    """The line a frame is drawn with: the clock, the decision and the reward so far;
    for the final frame the outcome counts and the episode's total reward."""
    if frame.final:
        counts = {s: frame.states.count(s) for s in ("served", "late", "expired")}
        outcome = ", ".join(f"{k} {v}" for k, v in counts.items())
        return f"t = {frame.time:.0f} min, episode over ({outcome})   total reward {frame.reward:g}"
    head = f"t = {frame.time:.0f} min, vehicle {frame.vehicle} decides -> node {frame.action}"
    return f"{head}   reward so far {frame.reward:g}"


def episode_frames(
    config: EnvConfig,
    instance: Any,
    trajectory_one: Any,
    initial_reward: float = 0.0,
    *,
    final_frame: bool = True,
) -> list[Frame]:
    """One `Frame` per live decision of one recorded episode (fields [T]; record the
    rollout with `record_observations=True`), then, if the episode ended within the
    trajectory and `final_frame`, one for its end (`Frame.final`): every vehicle where
    its last decision took it (the clock: when the last one gets there), the customers
    not visited expired, and the total reward, summed in float32 as the environment
    sums it, so it equals the final `State.total_reward`. `initial_reward`: what `init`
    already gave (its timestep's reward, e.g. customers expired before the first
    decision)."""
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
    valid = np.asarray(trajectory_one.valid, bool)
    ended = bool(legs) and bool(np.asarray(trajectory_one.done, bool)[legs[-1].step])
    if final_frame and ended:
        total = np.float32(initial_reward)
        for r in rewards[valid].astype(np.float32):  # as `VRPTW.step` adds them
            total = np.float32(total + r)
        xy = np.repeat(node_xy[:1], m, axis=0)
        for v, g in last.items():
            xy[v] = node_xy[g.to_node]
        states = tuple(
            ("served" if visited[j] == OUTCOME_SERVED else "late") if j in visited else "expired"
            for j in range(1, n + 1)
        )
        end = max(max(g.arrival, g.depart) for g in legs)
        frames.append(
            Frame(
                step=int(valid.sum()),
                time=float(end),
                vehicle=-1,
                vehicle_xy=xy,
                states=states,
                observed_customers=(),
                observed_vehicles=(),
                action=-1,
                reward=float(total),
                final=True,
            )
        )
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
    """Writes the frames as an animated GIF (`.gif`, `fps` frames a second) or a
    self-contained HTML page (`.html`: the frames embedded as PNG data URIs, each with
    its `frame_caption` as text, buttons to play / pause at `fps`, step back and forward,
    go to the first and the last frame, and a slider; `title` as the page's title; no
    reference to the network). Returns `path`."""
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
        me = f.vehicle_xy[f.vehicle] if f.vehicle >= 0 else None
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
        ax.set_title((f"{title}\n" if title else "") + frame_caption(f), fontsize=9)
        ax.legend(fontsize=7, loc="upper right")

    try:
        if path.suffix.lower() == ".gif":
            anim = FuncAnimation(fig, draw, frames=len(frames), interval=1000 / fps)
            anim.save(path, writer=PillowWriter(fps=fps))
        else:
            images = []
            for k in range(len(frames)):
                draw(k)
                buffer = io.BytesIO()
                # No "Software" text chunk: matplotlib's names its web site.
                fig.savefig(buffer, format="png", metadata={"Software": None})
                images.append(
                    "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()
                )
            captions = [frame_caption(f) for f in frames]
            path.write_text(_html_page(title or "jaxvrp episode", images, captions, fps), "utf-8")
    finally:
        plt.close(fig)
    return path


def _script_value(value: Any) -> str:
    """`value` as a JavaScript literal that is safe inside a <script> element."""
    text = json.dumps(value)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _html_page(title: str, images: list[str], captions: list[str], fps: float) -> str:
    """The animation's page: `images` (data URIs) shown one at a time with `captions`."""
    return (
        _PAGE.replace("@TITLE@", html.escape(title))
        .replace("@LAST@", str(len(images) - 1))
        .replace("@INTERVAL@", repr(1000.0 / fps))
        .replace("@CAPTIONS@", _script_value(captions))
        .replace("@FRAMES@", _script_value(images))
    )


# Plain HTML, CSS and script, nothing fetched: every button a Unicode label.
_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>@TITLE@</title>
<style>
body { font-family: sans-serif; margin: 1em; color: #222; }
h1 { font-size: 1.05em; font-weight: normal; margin: 0 0 0.5em; }
#frame { display: block; max-width: 100%; height: auto; border: 1px solid #ccc; }
#caption { margin: 0.5em 0; font-family: monospace; }
.controls { display: flex; flex-wrap: wrap; align-items: center; gap: 0.4em; max-width: 40em; }
.controls button { font-size: 1em; padding: 0.2em 0.6em; }
#slider { flex: 1 1 12em; }
</style>
</head>
<body>
<h1>@TITLE@</h1>
<img id="frame" alt="a frame of the episode">
<p id="caption"></p>
<div class="controls">
<button type="button" id="first" title="first frame (Home)">\u23ee first</button>
<button type="button" id="back" title="step back (left arrow)">\u25c0 back</button>
<button type="button" id="play" title="play / pause (space)">\u25b6 play</button>
<button type="button" id="forward" title="step forward (right arrow)">next \u25b6</button>
<button type="button" id="last" title="last frame (End)">last \u23ed</button>
<input type="range" id="slider" min="0" max="@LAST@" step="1" value="0" aria-label="frame">
<span id="counter"></span>
</div>
<script>
"use strict";
(function () {
  const frames = @FRAMES@;
  const captions = @CAPTIONS@;
  const interval = @INTERVAL@;
  const byId = (id) => document.getElementById(id);
  const img = byId("frame"), caption = byId("caption"), slider = byId("slider");
  const counter = byId("counter"), play = byId("play");
  let k = 0, timer = null;
  function show(i) {
    k = Math.max(0, Math.min(frames.length - 1, i));
    img.src = frames[k];
    caption.textContent = captions[k];
    slider.value = String(k);
    counter.textContent = (k + 1) + " / " + frames.length;
  }
  function pause() {
    if (timer !== null) { clearInterval(timer); timer = null; }
    play.textContent = "\u25b6 play";
  }
  function start() {
    if (k >= frames.length - 1) { show(0); }
    play.textContent = "\u23f8 pause";
    timer = setInterval(function () {
      if (k >= frames.length - 1) { pause(); } else { show(k + 1); }
    }, interval);
  }
  play.onclick = function () { if (timer === null) { start(); } else { pause(); } };
  byId("first").onclick = function () { pause(); show(0); };
  byId("back").onclick = function () { pause(); show(k - 1); };
  byId("forward").onclick = function () { pause(); show(k + 1); };
  byId("last").onclick = function () { pause(); show(frames.length - 1); };
  slider.oninput = function () { pause(); show(Number(slider.value)); };
  document.addEventListener("keydown", function (e) {
    if (e.target === slider || e.altKey || e.ctrlKey || e.metaKey) { return; }
    const moves = { ArrowLeft: k - 1, ArrowRight: k + 1, Home: 0, End: frames.length - 1 };
    if (e.key in moves) { pause(); show(moves[e.key]); e.preventDefault(); }
    else if (e.key === " " && e.target.tagName !== "BUTTON") {  // a button clicks itself
      play.onclick(); e.preventDefault();
    }
  });
  show(0);
})();
</script>
</body>
</html>
"""
