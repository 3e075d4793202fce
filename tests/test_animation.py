"""The episode animation (`jaxvrp.env.animation`, `jaxvrp render`): what the frames encode
for the hand-built episode of tests/test_viewer.py, and the files written from them."""

from __future__ import annotations

import html
import json
import re

import jax
import pytest
from test_viewer import TINY_ACTIONS, TINY_CONFIG, replay_policy, tiny_instance

from jaxvrp.env.animation import episode_frames, frame_caption, save_episode_animation
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.rollout import rollout
from jaxvrp.env.viewer import take_instance


@pytest.fixture(scope="module")
def tiny_run():
    """The frames of the hand-built episode and its final `State.total_reward`."""
    env = VRPTW(TINY_CONFIG)
    state, ts = env.init(tiny_instance(), 1, 3)
    batch = lambda tree: jax.tree.map(lambda x: x[None], tree)  # noqa: E731

    @jax.jit
    def run(key, s, t):
        return rollout(env, replay_policy(TINY_ACTIONS), key, s, t, num_steps=10,
                       record_observations=True)  # fmt: skip

    final, _, traj = run(jax.random.key(0), batch(state), batch(ts))
    frames = episode_frames(TINY_CONFIG, tiny_instance(), take_instance(traj, 0), float(ts.reward))
    return frames, float(final.total_reward[0])


@pytest.fixture(scope="module")
def tiny_frames(tiny_run):
    return tiny_run[0]


def test_frames_encode_the_hand_computed_episode(tiny_frames):
    # The schedule of test_viewer's hand-worked episode: v0 -> c1 (3, 4) served, v1 ->
    # c3 (8, 6) late at 10, v1 back (10..20), v0 invalid -> depot (15..20), both wait
    # for c2's reveal at 25, v0 finishes, v1 -> c2 (6, 8).
    # Then the end, no vehicle acting: the clock when v1 reaches c2 (25 + 10).
    got = [(f.step, f.time, f.vehicle, f.action) for f in tiny_frames]
    assert got == [(0, 0, 0, 1), (1, 0, 1, 3), (2, 10, 1, 0), (3, 15, 0, 2), (4, 20, 0, 0),
                   (5, 20, 1, 0), (6, 25, 0, 0), (7, 25, 1, 2), (8, 35, -1, -1)]  # fmt: skip
    assert [f.final for f in tiny_frames] == [False] * 8 + [True]
    positions = [f.vehicle_xy.tolist() for f in tiny_frames]
    assert positions[0] == positions[1] == [[0, 0], [0, 0]]  # both at the depot at t = 0
    assert positions[2] == [[3, 4], [8, 6]]  # t = 10: v0 at c1, v1 just reached c3
    assert positions[3] == [[3, 4], [4, 3]]  # t = 15: v1 half-way back from c3 (10..20)
    assert positions[4] == positions[7] == [[0, 0], [0, 0]]
    assert positions[8] == [[0, 0], [6, 8]]  # each where its last decision took it
    states = [f.states for f in tiny_frames]
    assert states[0] == ("pending", "hidden", "pending")  # c2 appears at 25
    assert states[2] == ("served", "hidden", "late")
    assert states[6] == ("served", "pending", "late")  # revealed at t = 25
    assert states[8] == ("served", "served", "late")
    # the acting vehicle's neighbourhood: k2 = 3 pending customers, nearest first; k1 = 1
    assert tiny_frames[0].observed_customers == (1, 3)
    assert tiny_frames[0].observed_vehicles == (1,)
    assert tiny_frames[6].observed_customers == (2,)
    # the running reward: +1 for c1 at the first decision, -1 for c3 late at the second
    assert [f.reward for f in tiny_frames[:3]] == [0.0, 1.0, 0.0]
    # The last decision (v1 -> c2, +1) is in no decision's "so far": the final frame
    # holds the total, the rollout's own.
    assert tiny_frames[7].reward == 0.0 and tiny_frames[8].reward == 1.0
    assert frame_caption(tiny_frames[8]).endswith("total reward 1")


def test_the_animation_files_hold_a_frame_per_decision_and_the_end(tiny_run, tmp_path):
    from PIL import Image

    tiny_frames, total = tiny_run
    assert tiny_frames[-1].final and tiny_frames[-1].reward == total
    gif = save_episode_animation(tmp_path / "e.gif", TINY_CONFIG, tiny_instance(), tiny_frames)
    with Image.open(gif) as im:
        assert im.n_frames == len(tiny_frames) == 9  # 8 decisions and the end
    title = "replay <tiny> & co"
    page = save_episode_animation(
        tmp_path / "e.html", TINY_CONFIG, tiny_instance(), tiny_frames, fps=4, title=title
    )
    text = page.read_text(encoding="utf-8")
    assert text.count("data:image/png;base64") == 9 and "<script" in text
    # Self-contained: nothing fetched from the network (matplotlib's to_jshtml took its
    # button icons from a CDN).
    network = r"https?:|//cdn|<link\b|<script[^>]*\bsrc\b|\bsrc\s*=\s*[\"'](?!data:)|@import|url\("
    assert re.search(network, text, re.IGNORECASE) is None
    assert f"<title>{html.escape(title)}</title>" in text and "<tiny>" not in text
    assert "const interval = 250.0;" in text  # 4 frames a second
    captions = json.loads(re.search(r"const captions = (\[.*?\]);", text).group(1))
    assert captions == [frame_caption(f) for f in tiny_frames]
    assert captions[-1].endswith(f"total reward {total:g}") and "episode over" in captions[-1]
    with pytest.raises(ValueError, match=r"\.gif or \.html"):
        save_episode_animation(tmp_path / "e.mp4", TINY_CONFIG, tiny_instance(), tiny_frames)
