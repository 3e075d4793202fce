"""The episode animation (`jaxvrp.env.animation`, `jaxvrp render`): what the frames encode
for the hand-built episode of tests/test_viewer.py, and the files written from them."""

from __future__ import annotations

import jax
import pytest
from test_viewer import TINY_ACTIONS, TINY_CONFIG, replay_policy, tiny_instance

from jaxvrp.env.animation import episode_frames, save_episode_animation
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.rollout import rollout
from jaxvrp.env.viewer import take_instance


@pytest.fixture(scope="module")
def tiny_frames():
    env = VRPTW(TINY_CONFIG)
    state, ts = env.init(tiny_instance(), 1, 3)
    batch = lambda tree: jax.tree.map(lambda x: x[None], tree)  # noqa: E731

    @jax.jit
    def run(key, s, t):
        return rollout(env, replay_policy(TINY_ACTIONS), key, s, t, num_steps=10,
                       record_observations=True)  # fmt: skip

    _, _, traj = run(jax.random.key(0), batch(state), batch(ts))
    return episode_frames(TINY_CONFIG, tiny_instance(), take_instance(traj, 0), float(ts.reward))


def test_frames_encode_the_hand_computed_episode(tiny_frames):
    # The schedule of test_viewer's hand-worked episode: v0 -> c1 (3, 4) served, v1 ->
    # c3 (8, 6) late at 10, v1 back (10..20), v0 invalid -> depot (15..20), both wait
    # for c2's reveal at 25, v0 finishes, v1 -> c2 (6, 8).
    got = [(f.step, f.time, f.vehicle, f.action) for f in tiny_frames]
    assert got == [(0, 0, 0, 1), (1, 0, 1, 3), (2, 10, 1, 0), (3, 15, 0, 2), (4, 20, 0, 0),
                   (5, 20, 1, 0), (6, 25, 0, 0), (7, 25, 1, 2)]  # fmt: skip
    positions = [f.vehicle_xy.tolist() for f in tiny_frames]
    assert positions[0] == positions[1] == [[0, 0], [0, 0]]  # both at the depot at t = 0
    assert positions[2] == [[3, 4], [8, 6]]  # t = 10: v0 at c1, v1 just reached c3
    assert positions[3] == [[3, 4], [4, 3]]  # t = 15: v1 half-way back from c3 (10..20)
    assert positions[4] == positions[7] == [[0, 0], [0, 0]]
    states = [f.states for f in tiny_frames]
    assert states[0] == ("pending", "hidden", "pending")  # c2 appears at 25
    assert states[2] == ("served", "hidden", "late")
    assert states[6] == ("served", "pending", "late")  # revealed at t = 25
    # the acting vehicle's neighbourhood: k2 = 3 pending customers, nearest first; k1 = 1
    assert tiny_frames[0].observed_customers == (1, 3)
    assert tiny_frames[0].observed_vehicles == (1,)
    assert tiny_frames[6].observed_customers == (2,)
    # the running reward: +1 for c1 at the first decision, -1 for c3 late at the second
    assert [f.reward for f in tiny_frames[:3]] == [0.0, 1.0, 0.0]


def test_the_animation_files_hold_a_frame_per_decision(tiny_frames, tmp_path):
    from PIL import Image

    gif = save_episode_animation(tmp_path / "e.gif", TINY_CONFIG, tiny_instance(), tiny_frames)
    with Image.open(gif) as im:
        assert im.n_frames == len(tiny_frames) == 8
    html = save_episode_animation(tmp_path / "e.html", TINY_CONFIG, tiny_instance(), tiny_frames)
    text = html.read_text()
    assert text.count("data:image/png;base64") == 8 and "<script" in text
    with pytest.raises(ValueError, match=r"\.gif or \.html"):
        save_episode_animation(tmp_path / "e.mp4", TINY_CONFIG, tiny_instance(), tiny_frames)
