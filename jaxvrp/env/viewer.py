"""Pictures of one episode: a route map and a per-vehicle timeline (matplotlib, optional).

`episode_schedule` replays the decisions of one episode in plain NumPy and returns one
`Leg` per decision (what each vehicle did, and when); `render_episode` draws the map and
the Gantt-style timeline from it. matplotlib is imported only inside the drawing
functions (`pip install jaxvrp[plot]`), through `matplotlib.figure.Figure`, so rendering
works headless and never touches pyplot's global state.

Usage::

    state, ts = batch_reset(env, key, 1, k1, k2)
    final, _, traj = rollout(env, policy, key, state, ts)
    fig = render_episode(env.config, take_instance(state.instance, 0),
                         take_instance(traj, 0), np.asarray(final.status[0]))
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import numpy as np

from jaxvrp.env.constants import EXPIRED, LATE, SERVED

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from jaxvrp.env.config import EnvConfig

# Outcomes of a decision (`Leg.outcome`).
OUTCOME_SERVED = "served"  # to a customer, arrival <= due: travel, wait for ready, service
OUTCOME_LATE = "late"  # to a customer, arrival > due: travel, then free at arrival
OUTCOME_RETURN = "return"  # to the depot from elsewhere: travel back
OUTCOME_WAIT = "wait"  # depot while at the depot, a customer still hidden: idle until reveal
OUTCOME_FINISH = "finish"  # depot while at the depot, nothing hidden: the vehicle is done
OUTCOMES = (OUTCOME_SERVED, OUTCOME_LATE, OUTCOME_RETURN, OUTCOME_WAIT, OUTCOME_FINISH)

_DPI = 120

# Final customer outcome colours (map) and timeline kinds.
_STATUS_COLOURS = {"served": "#2ca02c", "late": "#ff7f0e", "expired": "#d62728"}
_STATUS_MARKERS = {"served": ("o", 70), "late": ("s", 70), "expired": ("X", 95)}
_KIND_COLOURS = {
    "travel": "#9ecae1",
    "return": "#d9d9d9",
    "ready_wait": "#fee391",
    "service": "#31a354",
    "idle": "#f7f7f7",
}


class Leg(NamedTuple):
    """One decision of one vehicle, replayed (times in minutes, nodes 0 = depot)."""

    step: int  # index of the decision in the trajectory
    vehicle: int  # the acting vehicle
    from_node: int  # node the vehicle was at when it decided
    to_node: int  # node it went to (0 for return / wait / finish and invalid actions)
    depart: float  # the decision time t
    arrival: float  # t + travel time (t for wait / finish)
    start: float  # service start: max(arrival, ready) if served, else arrival (wait: t)
    end: float  # when the vehicle is free again (wait: the next reveal; finish: t)
    outcome: str  # one of OUTCOMES
    action: int  # the node the policy chose
    invalid: bool  # the action was outside the mask and executed as the depot


def take_instance(tree: Any, i: int) -> Any:
    """Element `i` of a batched pytree (instance, state, trajectory) as NumPy arrays."""
    return jax.tree.map(lambda x: np.asarray(x[i]), tree)


def episode_schedule(config: EnvConfig, instance: Any, trajectory_one: Any) -> list[Leg]:
    """Replays one episode's decisions and returns one `Leg` per live decision.

    `trajectory_one` is the trajectory of ONE instance (fields [T], e.g.
    `take_instance(trajectory, i)`); only entries with `valid` are used, an action
    flagged `invalid_action` is replayed as the depot (as the environment executed it).
    Arithmetic is float32 like the environment's, so on-time / late outcomes match it.
    """
    inst = _numpy_instance(instance)
    n = config.num_customers
    action = np.asarray(trajectory_one.action)
    if action.ndim != 1:
        raise ValueError(
            "trajectory_one must hold one episode (fields [T]); got action of shape "
            f"{action.shape}: slice a batch with take_instance(trajectory, i)"
        )
    valid = np.asarray(trajectory_one.valid, bool)
    vehicle = np.asarray(trajectory_one.vehicle, np.int64)
    time = np.asarray(trajectory_one.time, np.float32)
    invalid = np.asarray(trajectory_one.invalid_action, bool)

    node_xy = np.concatenate([inst["depot_xy"][None], inst["customer_xy"]], axis=0)
    here = np.zeros(config.num_vehicles, np.int64)  # every vehicle starts at the depot
    legs = []
    for step in np.flatnonzero(valid):
        v, t, chosen = int(vehicle[step]), time[step], int(action[step])
        node = 0 if invalid[step] or not 0 <= chosen <= n else chosen
        src = int(here[v])
        delta = node_xy[node] - node_xy[src]
        dist = np.sqrt(delta[0] * delta[0] + delta[1] * delta[1])
        arrival = np.float32(t + dist / inst["speed"][v, node])
        if node != 0:
            j = node - 1
            if arrival <= inst["due"][j]:
                outcome = OUTCOME_SERVED
                start = np.maximum(arrival, inst["ready"][j])
                end = np.float32(start + inst["service"][j])
            else:
                outcome, start, end = OUTCOME_LATE, arrival, arrival
        elif src != 0:
            outcome, start, end = OUTCOME_RETURN, arrival, arrival
        else:
            hidden = inst["reveal"] > t  # the env revealed every reveal <= t already
            arrival = start = t
            if hidden.any():
                outcome, end = OUTCOME_WAIT, inst["reveal"][hidden].min()
            else:
                outcome, end = OUTCOME_FINISH, t
        here[v] = node
        legs.append(
            Leg(
                step=int(step),
                vehicle=v,
                from_node=src,
                to_node=node,
                depart=float(t),
                arrival=float(arrival),
                start=float(start),
                end=float(end),
                outcome=outcome,
                action=chosen,
                invalid=bool(invalid[step]),
            )
        )
    return legs


def schedule_status(config: EnvConfig, legs: list[Leg]) -> np.ndarray:
    """[N] int32: SERVED / LATE for the customers the legs visited, EXPIRED elsewhere
    (what the final status must be once the episode has ended)."""
    status = np.full(config.num_customers, EXPIRED, np.int32)
    for leg in legs:
        if leg.outcome == OUTCOME_SERVED:
            status[leg.to_node - 1] = SERVED
        elif leg.outcome == OUTCOME_LATE:
            status[leg.to_node - 1] = LATE
    return status


def render_episode(
    config: EnvConfig,
    instance: Any,
    trajectory_one: Any,
    final_status: Any,
    *,
    title: str | None = None,
) -> Figure:
    """A figure of one episode: route map (left) and per-vehicle timeline (right).

    Map: the depot, customers coloured by `final_status` [N] (served / late / expired;
    anything still hidden or pending counts as expired), dynamic requests (reveal > 0)
    with a black ring, each vehicle's route from the depot with arrows. Timeline: one row
    per vehicle with bars for travel, return to the depot, waiting for the ready time,
    service and idling at the depot until a reveal; late arrivals and finishes as
    markers; the time window [ready, due] of every visited customer that has one as a
    thin bracket above its visit; the horizon as a dashed line. Units: km, minutes.
    """
    figure_cls, legend_handles = _require_matplotlib()
    inst = _numpy_instance(instance)
    legs = episode_schedule(config, instance, trajectory_one)
    status = np.asarray(final_status)
    m = config.num_vehicles
    colours = _vehicle_colours(m)

    fig = figure_cls(figsize=(17.5, 8.0), dpi=_DPI, layout="constrained")
    grid = fig.add_gridspec(1, 2, width_ratios=(1.0, 1.45))
    ax_map = fig.add_subplot(grid[0, 0])
    ax_gantt = fig.add_subplot(grid[0, 1])
    _draw_map(ax_map, config, inst, legs, status, colours, legend_handles)
    _draw_timeline(ax_gantt, config, inst, legs, colours, legend_handles)

    served = int(np.sum(status == SERVED))
    late = int(np.sum(status == LATE))
    expired = config.num_customers - served - late
    reward = float(np.sum(inst["price"][status == SERVED])) - config.penalty * (late + expired)
    summary = (
        f"N={config.num_customers} customers, M={m} vehicles, H={config.horizon:g} min  |  "
        f"served {served}, late {late}, expired {expired}  |  total reward {reward:g}"
    )
    fig.suptitle(summary if title is None else f"{title}\n{summary}", fontsize=13)
    return fig


def save_episode_png(
    path: Any, config: EnvConfig, instance: Any, trajectory_one: Any, final_status: Any, **kw
) -> Any:
    """Renders the episode (`render_episode`, keyword arguments passed on) to a PNG at
    `path` and returns `path`."""
    fig = render_episode(config, instance, trajectory_one, final_status, **kw)
    fig.savefig(path, dpi=_DPI, format="png")
    return path


# ---------------------------------------------------------------------- drawing


def _draw_map(ax, config, inst, legs, status, colours, handles) -> None:
    xy = inst["customer_xy"]
    depot = inst["depot_xy"]
    node_xy = np.concatenate([depot[None], xy], axis=0)

    for v in range(config.num_vehicles):
        stops = [leg.to_node for leg in legs if leg.vehicle == v and leg.outcome in _MOVES]
        if not stops:
            continue
        path = node_xy[[0, *stops]]
        ax.plot(path[:, 0], path[:, 1], "-", color=colours[v], lw=1.6, alpha=0.85, zorder=2)
        for a, b in itertools.pairwise(path):
            if np.hypot(*(b - a)) > 1e-6:
                ax.annotate(
                    "",
                    xy=a + 0.58 * (b - a),
                    xytext=a + 0.42 * (b - a),
                    arrowprops={"arrowstyle": "-|>", "color": colours[v], "lw": 1.2},
                    zorder=3,
                )

    # Outcomes differ in shape as well as colour: route colours reuse green/orange/red.
    kind = np.where(status == SERVED, "served", np.where(status == LATE, "late", "expired"))
    for name, colour in _STATUS_COLOURS.items():
        here = kind == name
        if here.any():
            marker, size = _STATUS_MARKERS[name]
            ax.scatter(
                xy[here, 0],
                xy[here, 1],
                s=size,
                marker=marker,
                c=colour,
                edgecolors="white",
                linewidths=0.8,
                zorder=4,
            )
    dynamic = inst["reveal"] > 0
    if dynamic.any():
        ax.scatter(
            xy[dynamic, 0],
            xy[dynamic, 1],
            s=150,
            facecolors="none",
            edgecolors="black",
            linewidths=1.4,
            zorder=4,
        )
    span = float(np.max(np.ptp(node_xy, axis=0)))
    for j, (offset, ha, va) in enumerate(_label_offsets(xy, reach=max(0.025 * span, 1e-3))):
        ax.annotate(
            str(j + 1),
            xy[j],
            xytext=offset,
            textcoords="offset points",
            ha=ha,
            va=va,
            fontsize=6.5,
            color="#333333",
            zorder=5,
        )
    ax.scatter([depot[0]], [depot[1]], marker="s", s=180, c="black", edgecolors="white", zorder=6)

    # A square box around the nodes, padded for markers and labels.
    lo, hi = node_xy.min(axis=0), node_xy.max(axis=0)
    centre, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1.0)
    half *= 1.08
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (km)")
    ax.set_ylabel("y (km)")
    ax.set_title("Routes (labels: customer node ids)")
    ax.grid(alpha=0.25)

    line2d, patch = handles
    entries = [
        line2d([], [], marker="s", ls="", ms=10, color="black", label="depot"),
        *(
            line2d([], [], marker=_STATUS_MARKERS[k][0], ls="", ms=9, color=c, mec="white", label=k)
            for k, c in _STATUS_COLOURS.items()
        ),
        line2d(
            [],
            [],
            marker="o",
            ls="",
            ms=11,
            mfc="none",
            mec="black",
            mew=1.4,
            label="dynamic request",
        ),
        line2d([], [], color="#555555", lw=1.6, label="route (colour = vehicle)"),
    ]
    ax.legend(
        handles=entries,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.08),
        ncol=3,
        fontsize=9,
        frameon=False,
    )


def _draw_timeline(ax, config, inst, legs, colours, handles) -> None:
    m = config.num_vehicles
    horizon = float(config.horizon)
    bar_h = 0.42
    window_y = 0.36  # bracket offset above the row centre (rows go down)
    label_space = 14.0  # minimum bar width (min) for an inline customer label

    def bar(y, t0, t1, kind, **kw):
        if t1 > t0:
            ax.broken_barh(
                [(t0, t1 - t0)],
                (y - bar_h / 2, bar_h),
                facecolors=_KIND_COLOURS[kind],
                edgecolors="#777777" if kind == "idle" else "none",
                linewidth=0.5,
                zorder=2,
                **kw,
            )

    end_time = horizon
    visit_count = np.zeros(m, np.int64)
    for leg in legs:
        y = leg.vehicle
        end_time = max(end_time, leg.end)
        if leg.outcome == OUTCOME_RETURN:
            bar(y, leg.depart, leg.arrival, "return")
        elif leg.outcome == OUTCOME_WAIT:
            bar(y, leg.depart, leg.end, "idle", hatch="////")
        elif leg.outcome == OUTCOME_FINISH:
            ax.plot([leg.depart], [y], marker="|", ms=14, mew=2.0, color="black", zorder=4)
        else:
            j = leg.to_node - 1
            bar(y, leg.depart, leg.arrival, "travel")
            if leg.outcome == OUTCOME_SERVED:
                bar(y, leg.arrival, leg.start, "ready_wait")
                bar(y, leg.start, leg.end, "service")
                if leg.end - leg.start >= label_space:
                    ax.text(
                        (leg.start + leg.end) / 2,
                        y,
                        str(leg.to_node),
                        ha="center",
                        va="center",
                        fontsize=6.5,
                        color="white",
                        zorder=5,
                    )
            else:
                ax.plot(
                    [leg.arrival],
                    [y],
                    marker="X",
                    ms=8,
                    color=_STATUS_COLOURS["late"],
                    mec="black",
                    mew=0.6,
                    zorder=5,
                )
            if inst["has_tw"][j]:
                # Alternate two heights so windows of consecutive visits stay apart; a
                # dotted drop links each window to its visit (for a late one, the dotted
                # stretch from due to arrival is the lateness).
                wy = y - window_y - 0.1 * (visit_count[y] % 2)
                late = leg.outcome == OUTCOME_LATE
                colour = _STATUS_COLOURS["late"] if late else "#444444"
                ready, due = float(inst["ready"][j]), float(inst["due"][j])
                ax.plot([ready, due], [wy, wy], color=colour, lw=1.1, marker="|", ms=5, zorder=3)
                ax.plot(
                    [min(max(leg.start, ready), due), leg.start, leg.start],
                    [wy, wy, y - bar_h / 2],
                    color=colour,
                    lw=0.8,
                    ls=":",
                    zorder=3,
                )
            visit_count[y] += 1

    ax.axvline(horizon, color="black", ls="--", lw=1.2, zorder=1)
    ax.set_xlim(0.0, end_time * 1.01 + 2.0)
    ax.set_ylim(m - 0.4, -0.75)
    ax.set_yticks(range(m))
    ax.set_yticklabels([f"vehicle {v}" for v in range(m)], fontsize=9)
    for v, label in enumerate(ax.get_yticklabels()):
        label.set_color(colours[v])
        label.set_fontweight("bold")
    ax.set_xlabel("time (minutes)")
    ax.set_title("Timeline (labels: customer node ids)")
    ax.grid(axis="x", alpha=0.25)
    ax.tick_params(axis="y", length=0)

    line2d, patch = handles
    entries = [
        patch(facecolor=_KIND_COLOURS["travel"], label="travel to customer"),
        patch(facecolor=_KIND_COLOURS["return"], label="return to depot"),
        patch(facecolor=_KIND_COLOURS["ready_wait"], label="wait for ready time"),
        patch(facecolor=_KIND_COLOURS["service"], label="service (on time)"),
        patch(
            facecolor=_KIND_COLOURS["idle"],
            edgecolor="#777777",
            hatch="////",
            label="idle at depot until a reveal",
        ),
        line2d(
            [],
            [],
            marker="X",
            ls="",
            ms=8,
            color=_STATUS_COLOURS["late"],
            mec="black",
            mew=0.6,
            label="late arrival",
        ),
        line2d([], [], marker="|", ls="", ms=12, mew=2.0, color="black", label="finished"),
        line2d([], [], color="#444444", lw=1.0, marker="|", ms=5, label="time window"),
        line2d([], [], color="black", ls="--", lw=1.2, label=f"horizon H = {horizon:g}"),
    ]
    ax.legend(
        handles=entries,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.08),
        ncol=5,
        fontsize=9,
        frameon=False,
    )


_MOVES = (OUTCOME_SERVED, OUTCOME_LATE, OUTCOME_RETURN)

# Label positions around a marker: (offset in points, ha, va) and its direction (km).
_LABEL_SPOTS = (
    ((4, 3), "left", "bottom", (1.0, 1.0)),
    ((4, -3), "left", "top", (1.0, -1.0)),
    ((-4, 3), "right", "bottom", (-1.0, 1.0)),
    ((-4, -3), "right", "top", (-1.0, -1.0)),
)


def _label_offsets(xy: np.ndarray, reach: float = 2.5) -> list:
    """Greedy placement of customer labels: per customer, the corner whose label centre
    (`reach` km away diagonally) is farthest from the other customers and the labels already
    placed, so labels of close customers do not print over each other."""
    placed: list[np.ndarray] = []
    out = []
    for j, p in enumerate(xy):
        others = np.delete(xy, j, axis=0)
        best, best_score = _LABEL_SPOTS[0], -np.inf
        for spot in _LABEL_SPOTS:
            centre = p + reach * np.asarray(spot[3])
            obstacles = np.concatenate([others, np.asarray(placed).reshape(-1, 2)], axis=0)
            score = np.min(np.hypot(*(obstacles - centre).T)) if len(obstacles) else np.inf
            if score > best_score + 1e-9:
                best, best_score = spot, score
        placed.append(p + reach * np.asarray(best[3]))
        out.append(best[:3])
    return out


def _vehicle_colours(m: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if m <= 10 else "tab20"]
    return [cmap(v % cmap.N) for v in range(m)]


def _require_matplotlib():
    """(Figure, (Line2D, Patch)) from matplotlib, or an ImportError saying how to get it."""
    try:
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("jaxvrp.env.viewer needs matplotlib: pip install jaxvrp[plot]") from err
    return Figure, (Line2D, Patch)


def _numpy_instance(instance: Any) -> dict[str, np.ndarray]:
    """The instance fields as float32 NumPy arrays (has_tw as bool), like the env's."""
    fields = ("depot_xy", "customer_xy", "ready", "due", "service", "price", "reveal", "speed")
    out = {name: np.asarray(getattr(instance, name), np.float32) for name in fields}
    out["has_tw"] = np.asarray(instance.has_tw).astype(bool)
    if out["depot_xy"].shape != (2,):
        raise ValueError(
            "instance must be a single instance (depot_xy [2]); got depot_xy of shape "
            f"{out['depot_xy'].shape}: slice a batch with take_instance(instance, i)"
        )
    return out
