import json

import numpy as np
import pytest

from contract.wire import Choice
from envs import make_env
from trainer.feedback import LabelFileError, OracleFeedback, ReplayFeedback
from trainer.types import Query


def queries(env, n=50, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        a, b = rng.random(2).astype(np.float32) * 1.05, rng.random(2).astype(np.float32) * 1.05
        if env.world.is_free(np.stack([a, b])).all():
            out.append(Query(str(len(out)), a, b, env.world.goal_position.astype(np.float32)))
    return out


def test_noiseless_oracle_picks_the_geodesically_closer_state():
    env = make_env("four_rooms")
    qs = queries(env)
    labels = OracleFeedback(env).request(qs)
    for q, label in zip(qs, labels, strict=True):
        d_left, d_right = env.goal_distances(np.stack([q.left_state, q.right_state]), q.goal)
        assert label.choice == (Choice.RIGHT if d_right < d_left else Choice.LEFT)
        assert label.query_id == q.query_id


def test_oracle_mistakes_skips_and_noise():
    env = make_env("four_rooms")
    qs = queries(env, 200)
    truth = [label.choice for label in OracleFeedback(env).request(qs)]
    flipped = [label.choice for label in OracleFeedback(env, mistake_prob=1.0).request(qs)]
    assert all(a != b for a, b in zip(truth, flipped, strict=True))
    assert {label.choice for label in OracleFeedback(env, skip_prob=1.0).request(qs)} == {Choice.UNKNOWN}
    noisy = [label.choice for label in OracleFeedback(env, noise_std=0.5, seed=1).request(qs)]
    disagreement = np.mean([a != b for a, b in zip(truth, noisy, strict=True)])
    assert 0.05 < disagreement < 0.5


def write_jsonl(path, rows):
    path.write_text("\n".join(r if isinstance(r, str) else json.dumps(r) for r in rows) + "\n")


def test_replay_feedback_replays_the_file_in_order(tmp_path):
    rows = [{"left_state": [0.1, 0.2], "right_state": [0.3, 0.4], "goal": [0.8, 0.7], "choice": c}
            for c in ("left", "right", "unknown")]
    path = tmp_path / "labels.jsonl"
    write_jsonl(path, rows)
    source = ReplayFeedback(path, state_dim=2, goal_dim=2)
    env = make_env("four_rooms")
    first = source.request(queries(env, 2))
    second = source.request(queries(env, 2))
    assert [label.choice for label in first + second] == [Choice.LEFT, Choice.RIGHT, Choice.UNKNOWN]
    assert source.request(queries(env, 2)) == []


@pytest.mark.parametrize(
    "bad_row, message",
    [
        ("{not json", "line 2: not valid JSON"),
        ('{"left_state": [0.1, 0.2], "right_state": [0.3, 0.4], "goal": [0.8, 0.7], "choice": "up"}', "line 2: choice"),
        ('{"left_state": [0.1], "right_state": [0.3, 0.4], "goal": [0.8, 0.7], "choice": "left"}',
         "line 2: left_state has 1 numbers but this env needs 2"),
        ('{"right_state": [0.3, 0.4], "goal": [0.8, 0.7], "choice": "left"}', "line 2: left_state: Field required"),
    ],
)
def test_bad_rows_in_a_labels_file_name_the_line(tmp_path, bad_row, message):
    good = '{"left_state": [0.1, 0.2], "right_state": [0.3, 0.4], "goal": [0.8, 0.7], "choice": "left"}'
    path = tmp_path / "labels.jsonl"
    write_jsonl(path, [good, bad_row])
    with pytest.raises(LabelFileError, match=message):
        ReplayFeedback(path, state_dim=2, goal_dim=2)
