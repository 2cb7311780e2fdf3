import numpy as np
import pytest
import torch
from gymnasium import spaces

from contract.wire import Choice
from envs import make_env
from tests.utils.factories import traceable_trajectory
from trainer.breadcrumbs import BreadcrumbSampler, Mode, softmax_sample
from trainer.buffer import ReplayBuffer
from trainer.explorer import is_stuck
from trainer.goal_selector import GoalSelector, bradley_terry_loss
from trainer.policy import make_policy
from trainer.types import Label, PolicyBatch


# ---- Bradley-Terry ------------------------------------------------------------------------------
def test_bradley_terry_loss_direction():
    left_closer = torch.tensor([0])
    good = bradley_terry_loss(torch.tensor([0.1]), torch.tensor([2.0]), left_closer)
    bad = bradley_terry_loss(torch.tensor([2.0]), torch.tensor([0.1]), left_closer)
    tie = bradley_terry_loss(torch.tensor([1.0]), torch.tensor([1.0]), left_closer)
    assert good < tie < bad
    assert tie.item() == pytest.approx(np.log(2))


def test_bradley_terry_gradient_pulls_the_chosen_state_closer():
    f_left = torch.tensor([0.3], requires_grad=True)
    f_right = torch.tensor([-0.2], requires_grad=True)
    bradley_terry_loss(f_left, f_right, torch.tensor([0])).backward()  # "left is closer"
    p_left = np.exp(-0.3) / (np.exp(-0.3) + np.exp(0.2))
    # d loss / d f_left = 1 - P(left): descending lowers f_left; d / d f_right = -(1 - P(left))
    assert f_left.grad.item() == pytest.approx(1 - p_left, rel=1e-5)
    assert f_right.grad.item() == pytest.approx(-(1 - p_left), rel=1e-5)


def test_goal_selector_learns_an_ordering_from_comparisons():
    rng = np.random.default_rng(0)
    low, high = np.zeros(2, np.float32), np.ones(2, np.float32)
    selector = GoalSelector(low, high, low, high, hidden=(32, 32), steps_per_update=300, device=torch.device("cpu"))
    goal = np.array([0.9, 0.9], np.float32)
    labels = []
    for i in range(300):
        a, b = rng.random(2).astype(np.float32), rng.random(2).astype(np.float32)
        right = np.linalg.norm(b - goal) < np.linalg.norm(a - goal)
        labels.append(Label(str(i), a, b, goal, Choice.RIGHT if right else Choice.LEFT))
    labels.append(Label("skip", a, b, goal, Choice.UNKNOWN))
    selector.add(labels, rng)
    assert selector.num_labels == 300 and selector.skipped == 1
    metrics = selector.update(rng)
    assert metrics["accuracy"] > 0.85
    f = selector.distances(np.array([[0.9, 0.85], [0.1, 0.1]], np.float32), goal)
    assert f[0] < f[1]


def _near_pairs(rng, n, goal, mistakes):
    """Pairs of neighbouring states (as pairs of recent states are), right_closer by the true distance,
    flipped with probability ``mistakes``."""
    a = rng.random((n, 2)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.05, (n, 2)), 0, 1).astype(np.float32)
    right = np.linalg.norm(b - goal, axis=1) < np.linalg.norm(a - goal, axis=1)
    return a, b, right ^ (rng.random(n) < mistakes)


def _ranking_after_noisy_labels(flip_floor: float) -> float:
    """Train as the loop does (a few labels, then an update, 60 times) on neighbouring pairs a fifth
    of whose answers are wrong; the share of fresh pairs f then ranks as the true distance does."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    low, high, goal = np.zeros(2, np.float32), np.ones(2, np.float32), np.array([0.9, 0.9], np.float32)
    selector = GoalSelector(low, high, low, high, steps_per_update=50, flip_floor=flip_floor, device=torch.device("cpu"))
    for k in range(60):
        a, b, right = _near_pairs(rng, 20, goal, mistakes=0.2)
        selector.add([Label(f"{k}-{i}", a[i], b[i], goal, Choice.RIGHT if right[i] else Choice.LEFT)
                      for i in range(len(a))], rng)
        selector.update(rng)
    a, b, right = _near_pairs(rng, 2000, goal, mistakes=0.0)
    return float(((selector.distances(b, goal) < selector.distances(a, goal)) == right).mean())


def test_a_slip_floor_keeps_the_goal_selector_from_learning_mistakes_by_heart():
    # plain Bradley-Terry pulls on a wrong answer until f agrees with it; with the floor, an answer f
    # finds very unlikely pulls little (measured on the Pusher: 0.65-0.69 of pairs ranked right
    # against 0.83-0.88 with a floor of 0.1, journal 2026-12-25)
    plain, floored = _ranking_after_noisy_labels(0.0), _ranking_after_noisy_labels(0.1)
    assert floored > 0.83 and floored > plain + 0.04, (plain, floored)


def test_the_slip_floor_and_an_annotators_flip_compose_as_two_flips_in_a_row():
    low, high = np.zeros(2, np.float32), np.ones(2, np.float32)
    selector = GoalSelector(low, high, low, high, flip_floor=0.1, device=torch.device("cpu"))
    selector.relative_flips = torch.tensor([0.0, 1.0, 0.5])
    flips = selector._flip(torch.tensor([-1, 0, 1, 2]), modelled=True)
    assert flips.tolist() == pytest.approx([0.1, 0.1, 0.9, 0.5])  # no annotator: the typical one
    assert selector._flip(torch.tensor([-1, 0]), modelled=False).tolist() == pytest.approx([0.1, 0.1])
    plain = GoalSelector(low, high, low, high, device=torch.device("cpu"))
    assert plain._flip(torch.tensor([-1]), modelled=False) is None  # plain Bradley-Terry
    with pytest.raises(ValueError, match=r"selector_flip_floor must be in \[0, 0.5\)"):
        GoalSelector(low, high, low, high, flip_floor=0.5, device=torch.device("cpu"))


# ---- replay buffer and relabelling --------------------------------------------------------------
def test_relabelling_picks_only_later_states_of_the_same_trajectory():
    buffer = ReplayBuffer(capacity=8, max_length=30, state_dim=2, goal_dim=2, achieved_goal=lambda s: s, visit_bin=1.0)
    for i in range(12):  # wraps around the ring
        buffer.add(traceable_trajectory(i, length=5 + (i % 4) * 7))
    batch = buffer.sample(5000, np.random.default_rng(0))
    same_trajectory = batch.observations[:, 0] == batch.goals[:, 0]
    later = batch.goals[:, 1] > batch.observations[:, 1]
    assert same_trajectory.all() and later.all()
    assert set(np.unique(batch.observations[:, 0])) == set(range(4, 12))  # only the 8 newest survive
    # the action is the one taken at t1
    np.testing.assert_array_equal(batch.actions, batch.observations[:, 1].astype(int) % 9)
    # t2 reaches the final state too
    assert (batch.goals[:, 1] == 5 + (batch.goals[:, 0] % 4) * 7).any()


def test_recent_states_takes_the_last_steps_of_the_newest_trajectories():
    buffer = ReplayBuffer(capacity=8, max_length=30, state_dim=2, goal_dim=2, achieved_goal=lambda s: s, visit_bin=1.0)
    for i in range(5):
        buffer.add(traceable_trajectory(i, length=10))
    pool = buffer.recent_states(2, last_steps=3)
    assert sorted(map(tuple, pool.tolist())) == sorted((i, t) for i in (3, 4) for t in (8, 9, 10))


# ---- breadcrumbs --------------------------------------------------------------------------------
@pytest.mark.parametrize("temperature", [0.5, 1.0, 3.0])
def test_softmax_breadcrumbs_follow_the_temperature(temperature):
    scores = np.array([0.0, 0.5, 1.0, 2.0])
    rng = np.random.default_rng(1)
    n = 40_000
    counts = np.bincount([softmax_sample(scores, temperature, rng) for _ in range(n)], minlength=4)
    expected = np.exp(-scores / temperature) / np.exp(-scores / temperature).sum()
    np.testing.assert_allclose(counts / n, expected, atol=0.01)


def test_temperature_extremes():
    scores = np.array([3.0, 1.0, 2.0])
    rng = np.random.default_rng(0)
    assert softmax_sample(scores, 0.0, rng) == 1
    hot = np.bincount([softmax_sample(scores, 1e6, rng) for _ in range(6000)], minlength=3) / 6000
    np.testing.assert_allclose(hot, 1 / 3, atol=0.03)


def test_breadcrumb_modes():
    env = make_env("four_rooms")
    candidates = np.array([[0.8, 0.3], [0.3, 0.3], [0.3, 0.8], [0.7, 0.8]], np.float32)  # BR, BL, TL, TR
    goal = env.world.goal_position.astype(np.float32)
    rng = np.random.default_rng(0)
    oracle = BreadcrumbSampler(Mode.ORACLE, temperature=1.0, true_goal_prob=0.0, achieved_goal=lambda s: s)
    np.testing.assert_array_equal(oracle.sample(goal, candidates, env.goal_distances, rng), candidates[3])
    gcsl = BreadcrumbSampler(Mode.GCSL, temperature=1.0, true_goal_prob=0.0, achieved_goal=lambda s: s)
    np.testing.assert_array_equal(gcsl.sample(goal, candidates, env.goal_distances, rng), goal)
    uniform = BreadcrumbSampler(Mode.UNIFORM, temperature=1.0, true_goal_prob=0.0, achieved_goal=lambda s: s)
    visits = lambda states, g: np.array([5.0, 3.0, 0.0, 9.0])  # noqa: E731
    np.testing.assert_array_equal(uniform.sample(goal, candidates, visits, rng), candidates[2])


# ---- stuck detection ----------------------------------------------------------------------------
def test_stuck_detection_is_per_step():
    still = [np.array([0.0, 0.0]), np.array([0.0, 0.001]), np.array([0.001, 0.001]), np.array([0.0, 0.002])]
    assert is_stuck(still, window=3, threshold=0.01)
    # one real move inside the window: not stuck, although the window's overall spread is small
    moved = [np.array([0.0, 0.0]), np.array([0.02, 0.0]), np.array([0.021, 0.0]), np.array([0.021, 0.001])]
    assert not is_stuck(moved, window=3, threshold=0.01)
    assert is_stuck(moved, window=2, threshold=0.01)
    assert not is_stuck(still[:3], window=3, threshold=0.01), "needs window + 1 states"
    # a matrix norm over the window (the reference code's test) would call this stuck
    drift = [np.array([0.0, 0.0]), np.array([0.006, 0.0]), np.array([0.012, 0.0]), np.array([0.018, 0.0])]
    assert np.linalg.norm(np.diff(np.array(drift), axis=0)) < 0.011
    assert not is_stuck(drift, window=3, threshold=0.011)


def test_transitions_that_do_not_move_are_never_trained_on():
    buffer = ReplayBuffer(capacity=4, max_length=20, state_dim=2, goal_dim=2, achieved_goal=lambda s: s, visit_bin=1.0)
    trajectory = traceable_trajectory(0, length=12)
    states = trajectory.states.copy()
    states[5] = states[4]  # a "stay" (or a push into a wall): t=4 -> 5 does not move
    states[9] = states[8]
    buffer.add(type(trajectory)(**{**trajectory.__dict__, "states": states}))
    batch = buffer.sample(4000, np.random.default_rng(0))
    # the action encodes t1 (actions are t % 9, t < 12): t1 = 4 and t1 = 8 never come back
    assert not np.isin(batch.actions, [4, 8]).any()
    with_still = buffer.sample(4000, np.random.default_rng(0), skip_still=False)
    assert np.isin(with_still.actions, [4, 8]).any()


def test_gaussian_policy_learns_a_continuous_mapping():
    """The continuous head (tanh-Gaussian NLL) fits a(s, g) = (g - s) clipped, to a few mm."""
    from trainer.policy import GaussianPolicy
    from trainer.types import PolicyBatch

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    low, high = -np.ones(2), np.ones(2)
    policy = GaussianPolicy(low, high, low, high, low, high, hidden=(64, 64), lr=2e-3, device=torch.device("cpu"))

    def target(s, g):
        return np.clip(0.8 * (g - s), -0.95, 0.95)

    for _ in range(1500):
        s, g = rng.uniform(-1, 1, (128, 2)), rng.uniform(-1, 1, (128, 2))
        policy.update(PolicyBatch(s.astype(np.float32), g.astype(np.float32), target(s, g).astype(np.float32)))
    s, g = rng.uniform(-1, 1, (50, 2)), rng.uniform(-1, 1, (50, 2))
    greedy = np.array([policy.act(a.astype(np.float32), b.astype(np.float32), None) for a, b in zip(s, g, strict=True)])
    assert np.abs(greedy - target(s, g)).mean() < 0.05
    sampled = np.array([policy.act(s[0].astype(np.float32), g[0].astype(np.float32), rng) for _ in range(200)])
    assert np.all(np.abs(sampled) <= 1.0) and sampled.std(axis=0).max() < 0.2  # narrow after training


@pytest.mark.parametrize("discrete", [True, False])
def test_greedy_actions_come_from_the_weight_average(discrete):
    low, high = np.zeros(2, np.float32), np.ones(2, np.float32)
    space = spaces.Discrete(3) if discrete else spaces.Box(-1, 1, (2,), np.float32)
    rng = np.random.default_rng(0)
    kwargs = dict(hidden=(16,), lr=1e-2, device=torch.device("cpu"))
    plain = make_policy(space, low, high, low, high, **kwargs)
    assert plain.greedy_net is plain.net  # decay 0: greedy actions from the last weights
    policy = make_policy(space, low, high, low, high, average_decay=0.9, **kwargs)
    start = [p.detach().clone() for p in policy.net.parameters()]
    n = 32
    actions = rng.integers(0, 3, n) if discrete else rng.uniform(-0.9, 0.9, (n, 2)).astype(np.float32)
    batch = PolicyBatch(observations=rng.random((n, 2), dtype=np.float32), goals=rng.random((n, 2), dtype=np.float32),
                        actions=actions)
    policy.update(batch)
    for avg, first, now in zip(policy.greedy_net.parameters(), start, policy.net.parameters(), strict=True):
        assert torch.allclose(avg, 0.9 * first + 0.1 * now, atol=1e-6)
        assert not avg.requires_grad
    # greedy actions read the average; a checkpoint keeps it
    state = policy.state_dict()
    again = make_policy(space, low, high, low, high, average_decay=0.9, **kwargs)
    again.load_state_dict(state)
    s, g = np.array([0.2, 0.7], np.float32), np.array([0.9, 0.1], np.float32)
    np.testing.assert_allclose(again.act(s, g, None), policy.act(s, g, None))
    for a, b in zip(again.greedy_net.parameters(), policy.greedy_net.parameters(), strict=True):
        assert torch.equal(a, b)
    # exploration's greedy steps act with the last weights, as a rollout worker's copy (no average) does
    worker = make_policy(space, low, high, low, high, **kwargs)
    worker.load_acting_weights(policy.acting_weights(greedy=False))
    np.testing.assert_allclose(policy.greedy_actor(averaged=False)(s, g), worker.greedy_actor()(s, g))
    with pytest.raises(ValueError, match="average_decay"):
        make_policy(space, low, high, low, high, average_decay=1.0, **kwargs)


def test_a_pick_that_finds_nothing_is_never_trained_on():
    """The block tasks' cup position is inert: a failed pick moves only the cup and counts as still."""
    from envs import make_env
    from trainer.types import Trajectory

    env = make_env("block_stacking")
    try:
        obs, _ = env.reset(seed=0)
        red = env.positions(obs["observation"])[0][0, :2]
        actions = [np.array([-0.95, 0.95]), red / 0.2, np.array([0.5, -0.25])]  # miss, pick red, place it
        states = [obs["observation"]]
        for action in actions:
            states.append(env.step(action.astype(np.float32))[0]["observation"])
        states = np.asarray(states, np.float32)
        assert not np.array_equal(states[1], states[0])  # the cup moved
        trajectory = Trajectory(states=states, actions=np.asarray(actions, np.float32), breadcrumb=obs["desired_goal"],
                                goal=obs["desired_goal"], policy_steps=3, reached_breadcrumb=False, stuck=False)
        buffer = ReplayBuffer(capacity=2, max_length=10, state_dim=states.shape[1], goal_dim=9,
                              achieved_goal=env.achieved_goal, visit_bin=0.1, action_shape=(2,),
                              action_dtype=np.float32, inert_dims=env.inert_state_dims)
        buffer.add(trajectory)
        batch = buffer.sample(500, np.random.default_rng(0))
        assert not np.any(np.all(np.isclose(batch.actions, actions[0]), axis=1))
        assert np.any(np.all(np.isclose(batch.actions, actions[1]), axis=1))
    finally:
        env.close()


class _FixedPreferences:
    """A policy stub whose action probabilities are the same everywhere: right, then down, then up."""

    def __init__(self, avoid_loops: bool):
        self.avoid_loops = avoid_loops
        self.p = np.full(9, 0.01)
        self.p[[5, 1, 7]] = [0.5, 0.3, 0.15]  # right, down, up (action = (dy + 1) * 3 + dx + 1)

    def greedy_actor(self, averaged=True):
        from trainer.policy import LoopFreeGreedy

        if self.avoid_loops:
            return LoopFreeGreedy(lambda state, goal: self.p)
        return lambda state, goal: int(np.argmax(self.p))


def test_greedy_acting_never_repeats_a_choice_that_came_back():
    """Plain argmax pushes into the first wall until the horizon; the loop-free actor, whose first
    choice is the same, takes the next most likely action where the push left it in place, and
    reaches the goal round the wall. Until a state repeats, its actions are the argmax's."""
    from envs.nav2d import Nav2DEnv
    from trainer.evaluate import evaluate_episode
    from trainer.policy import LoopFreeGreedy

    layout = "#####\n#S#.#\n#..G#\n#####\n"  # right is a wall; the goal is down, then right
    env = Nav2DEnv(layout, cell_size=1.0, step_size=1.0, success_threshold=0.5, start_noise=0.0, goal_noise=0.0,
                   max_episode_steps=30, render_mode=None)
    plain = evaluate_episode(env, _FixedPreferences(False), seed=0, horizon=30, reach_threshold=0.5)
    assert not plain.success and plain.env_steps == 30  # pushing into the wall right of the start
    loop_free = evaluate_episode(env, _FixedPreferences(True), seed=0, horizon=30, reach_threshold=0.5)
    assert loop_free.success and loop_free.env_steps == 5  # right, right (still), down, right, right

    actor = LoopFreeGreedy(lambda state, goal: np.array([0.2, 0.5, 0.3]))
    a, b = np.zeros(2), np.ones(2)
    assert [actor(a, b), actor(b, b)] == [1, 1]  # new states: the argmax
    assert [actor(a, b), actor(a, b), actor(a, b)] == [2, 0, 1]  # back at a: untried ones, by likelihood, then anew


class _CountingPolicy(_FixedPreferences):
    """The fixed preferences, with a sampling ``act`` that counts its calls and always says "up"."""

    def __init__(self):
        super().__init__(avoid_loops=True)
        self.sampled = 0

    def act(self, state, goal, rng):
        self.sampled += 1
        return 7


@pytest.mark.parametrize("greedy_prob", [0.0, 0.5, 1.0])
def test_the_way_to_the_breadcrumb_takes_the_greedy_action_for_its_share_of_steps(greedy_prob):
    """return_greedy_prob = 1 goes to the breadcrumb as evaluation would (the loop-free actor round
    the wall); 0 samples every step, as before; in between, each step is one or the other."""
    from envs.nav2d import Nav2DEnv
    from trainer.explorer import Explorer

    layout = "#####\n#S#.#\n#..G#\n#####\n"
    env = Nav2DEnv(layout, cell_size=1.0, step_size=1.0, success_threshold=0.5, start_noise=0.0, goal_noise=0.0,
                   max_episode_steps=30, render_mode=None)
    explorer = Explorer(env, explore_steps=2, sticky_prob=0.0, stuck_window=3, stuck_threshold=0.5,
                        reach_threshold=0.5, greedy_prob=greedy_prob)
    obs, _ = env.reset(seed=0)
    policy = _CountingPolicy()
    trajectory = explorer.rollout(obs, policy, obs["desired_goal"], policy_budget=20, rng=np.random.default_rng(0))
    greedy_steps = trajectory.policy_steps + (3 if trajectory.stuck else 0) - policy.sampled  # (stuck: 3 trimmed)
    if greedy_prob == 1.0:
        assert trajectory.reached_breadcrumb and policy.sampled == 0
        assert trajectory.actions[: trajectory.policy_steps].tolist() == [5, 5, 1, 5, 5]
    elif greedy_prob == 0.0:
        assert greedy_steps == 0 and not trajectory.reached_breadcrumb  # "up" into the wall: stuck
        assert trajectory.stuck
    else:
        assert greedy_steps > 0 and policy.sampled > 0
    with pytest.raises(ValueError, match=r"return_greedy_prob must be in \[0, 1\].*got 1.5"):
        Explorer(env, explore_steps=2, sticky_prob=0.0, stuck_window=3, stuck_threshold=0.5, reach_threshold=0.5,
                 greedy_prob=1.5)
