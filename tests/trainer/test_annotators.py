"""A crowd of synthetic annotators with profiles, and the reliability model that learns who to
believe from the labels alone: profiles answer as they say, the estimates rank the adversarial and
lazy annotators at the bottom, and a selector with the model beats one without it against a crowd
with 30% adversarial annotators."""

import numpy as np
import pytest
import torch

from contract.wire import Choice
from envs import make_env
from tests.utils.factories import tiny_config
from trainer.feedback import (
    SyntheticCrowdFeedback,
    annotator_table,
    assign_profiles,
    parse_crowd_mix,
    spearman,
)
from trainer.goal_selector import GoalSelector
from trainer.loop import HuGE
from trainer.types import Query


def test_a_crowd_mix_is_parsed_and_assigned_in_its_proportions():
    assert parse_crowd_mix("oracle:0.6, lazy:0.2,random:0.2") == {"oracle": 0.6, "lazy": 0.2, "random": 0.2}
    for bad, said in (("oracle:0.5", "sum to 1"), ("oracle:1.5", r"in \[0, 1\]"), ("sleepy:1", "profiles oracle"),
                      ("oracle", "PROFILE:FRACTION"), ("oracle:x", "must be a number")):
        with pytest.raises(ValueError, match=said):
            parse_crowd_mix(bad)
    profiles = assign_profiles(20, {"oracle": 0.7, "adversarial": 0.3}, np.random.default_rng(0))
    assert sorted(profiles).count("adversarial") == 6 and len(profiles) == 20
    assert sorted(assign_profiles(3, {"oracle": 0.5, "random": 0.5}, np.random.default_rng(0))).count("oracle") in (1, 2)


@pytest.fixture(scope="module")
def env():
    e = make_env("four_rooms")
    yield e
    e.close()


def random_queries(env, count: int, seed: int) -> list[Query]:
    """Pairs of states from random walks, against the task's goal."""
    rng = np.random.default_rng(seed)
    states = []
    obs, _ = env.reset(seed=seed)
    goal = obs["desired_goal"]
    while len(states) < 2 * count:
        obs, *_ = env.step(int(rng.integers(env.action_space.n)))
        states.append(obs["observation"])
        if len(states) % 60 == 0:
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    order = rng.permutation(len(states))
    return [Query(f"q{i}", states[order[2 * i]], states[order[2 * i + 1]], goal) for i in range(count)]


def test_each_profile_answers_as_it_says(env):
    crowd = SyntheticCrowdFeedback(env, annotators=4, mix={"oracle": 0.25, "adversarial": 0.25, "lazy": 0.25,
                                                           "random": 0.25}, seed=1)
    by_profile = {p: a for a, p in crowd.profiles.items()}
    queries = [q for q in random_queries(env, 300, seed=2)
               if env.goal_distance(q.left_state, q.goal) != env.goal_distance(q.right_state, q.goal)]
    truth = [Choice.RIGHT if env.goal_distance(q.right_state, q.goal) < env.goal_distance(q.left_state, q.goal)
             else Choice.LEFT for q in queries]
    agree = {p: np.mean([crowd.answer(a, q) == t for q, t in zip(queries, truth, strict=True)])
             for p, a in by_profile.items()}
    assert agree["oracle"] == 1.0 and agree["adversarial"] == 0.0
    assert len({crowd.answer(by_profile["lazy"], q) for q in queries}) == 1
    assert 0.4 < agree["random"] < 0.6
    labels = crowd.request(queries[:50])
    assert {label.annotator for label in labels} <= set(crowd.profiles) and len({lb.annotator for lb in labels}) > 1


def fitted_selector(env, labels, *, reliability: bool) -> GoalSelector:
    torch.manual_seed(0)
    space = env.observation_space
    selector = GoalSelector(space["observation"].low, space["observation"].high, space["desired_goal"].low,
                            space["desired_goal"].high, hidden=(64, 64), steps_per_update=50,
                            holdout_fraction=0.0, reliability=reliability, device=torch.device("cpu"))
    rng = np.random.default_rng(0)
    selector.add(labels, rng)
    for _ in range(30):
        selector.update(rng)
    return selector


def agreement_with_the_truth(env, selector, queries) -> float:
    right = [selector.distances(np.stack([q.left_state, q.right_state]), q.goal) for q in queries]
    truth = [env.goal_distance(q.right_state, q.goal) < env.goal_distance(q.left_state, q.goal) for q in queries]
    return float(np.mean([(d[1] < d[0]) == t for d, t in zip(right, truth, strict=True)]))


def test_the_reliability_model_ranks_the_adversaries_last_and_learns_the_task_through_them(env):
    crowd = SyntheticCrowdFeedback(env, annotators=10, mix={"oracle": 0.7, "adversarial": 0.3}, seed=3)
    labels = crowd.request(random_queries(env, 1500, seed=4))
    test = random_queries(env, 400, seed=5)
    modelled = fitted_selector(env, labels, reliability=True)
    plain = fitted_selector(env, labels, reliability=False)
    estimates = modelled.reliabilities()
    adversaries = [a for a, p in crowd.profiles.items() if p == "adversarial"]
    honest = [a for a, p in crowd.profiles.items() if p == "oracle"]
    assert max(estimates[a] for a in adversaries) < 0.5 < min(estimates[a] for a in honest)
    table = annotator_table(modelled, crowd)
    assert table["reliability_ranking"]["spearman"] > 0.7 and len(table["annotators"]) == 10
    assert table["reliability_ranking"]["careless_at_bottom"] == 1.0
    assert {row["profile"] for row in table["annotators"]} == {"oracle", "adversarial"}
    # the model's selector orders unseen pairs as the true distance does more often than the plain one's
    assert agreement_with_the_truth(env, modelled, test) > agreement_with_the_truth(env, plain, test)


def fed_as_in_the_loop(env, crowd, queries, *, seed: int) -> GoalSelector:
    """A default goal selector given the crowd's answers as the loop gives them: ten at a time, an
    update after each batch."""
    space = env.observation_space
    selector = GoalSelector(space["observation"].low, space["observation"].high, space["desired_goal"].low,
                            space["desired_goal"].high, device=torch.device("cpu"))
    rng = np.random.default_rng(seed)
    for start in range(0, len(queries), 10):
        selector.add(crowd.request(queries[start:start + 10]), rng)
        selector.update(rng)
    return selector


def test_a_crowd_of_many_annotators_with_few_answers_each_does_not_learn_the_task_backwards(env):
    # as in the loop: 20 careful annotators (noise 0.3, skips 0.1), ten answers at a time and an update
    # after each batch. Fitted by gradient beside f, this seed's flip probabilities outran f at the
    # start and settled on the mirror solution (every e near 1, f backwards: 14% agreement with the
    # true order), which is how a crowd run through the server ended at success 0 in CI. Plain
    # Bradley-Terry orders 63% of these unseen pairs right; the model must not be backwards
    torch.manual_seed(1)
    crowd = SyntheticCrowdFeedback(env, annotators=20, mix={"oracle": 1.0}, noise_std=0.3, skip_prob=0.1, seed=1)
    selector = fed_as_in_the_loop(env, crowd, random_queries(env, 600, seed=101), seed=1)
    # every one of them could be a careful annotator (the top of each interval); the point estimates,
    # from about 30 answers each judged by a weak judge, are a guess that the interval shows
    assert min(high for _, high in selector.reliability_intervals().values()) > 0.5
    assert all(low <= selector.reliabilities()[a] <= high for a, (low, high) in selector.reliability_intervals().items())
    assert agreement_with_the_truth(env, selector, random_queries(env, 400, seed=5)) > 0.5


def test_adversaries_are_found_within_the_first_few_hundred_labels_as_they_arrive(env):
    # as in the loop: ten answers at a time, an update after each batch, and the E step judging each
    # answer by a fold net that never trained on it (f itself learns the answers by heart: in a
    # FourRooms run it found this crowd's adversaries only after several hundred labels)
    torch.manual_seed(2)
    crowd = SyntheticCrowdFeedback(env, annotators=20, mix={"oracle": 0.7, "adversarial": 0.3}, seed=2)
    selector = fed_as_in_the_loop(env, crowd, random_queries(env, 300, seed=102), seed=2)
    estimates = selector.reliabilities()
    adversaries = [estimates[a] for a, p in crowd.profiles.items() if p == "adversarial" and a in estimates]
    honest = [estimates[a] for a, p in crowd.profiles.items() if p == "oracle" and a in estimates]
    assert len(adversaries) == 6 and max(adversaries) < min(honest)
    assert np.median(adversaries) < np.median(honest) - 0.1
    # what f believes (trainer/goal_selector.py): a careful annotator in full, the frontier's
    # corrections included (r at 0, where the mixture likelihood is Bradley-Terry's); an adversary
    # as far as its dozen answers show, beyond the interval's end the previous rule trained with
    believed = {a: float(selector.relative_flips[i]) for a, i in selector.annotators.items()}
    lower = {a: float(selector.lower_flips[i]) for a, i in selector.annotators.items()}
    careful = [believed[a] for a, p in crowd.profiles.items() if p == "oracle" and a in believed]
    assert np.median(careful) < 0.01 and max(careful) < 0.1
    for a, p in crowd.profiles.items():
        if p == "adversarial":
            assert lower[a] < believed[a] <= 1 - estimates[a], (a, lower[a], believed[a], estimates[a])


def test_careless_annotators_with_few_answers_each_rank_below_the_careful_ones(env):
    # as in the loop, 400 labels from 20 annotators, 40% of them lazy or a coin. The estimate reported
    # is the point estimate: the interval's top (what f trained with until 2026-12-18) left most of them
    # tied with the careful annotators at 1.0 (Spearman 0.51 on this seed; 0.44 in kept FourRooms runs)
    torch.manual_seed(3)
    crowd = SyntheticCrowdFeedback(env, annotators=20, mix={"oracle": 0.6, "lazy": 0.2, "random": 0.2}, seed=3)
    selector = fed_as_in_the_loop(env, crowd, random_queries(env, 400, seed=103), seed=3)
    ranking = annotator_table(selector, crowd)["reliability_ranking"]
    assert ranking["spearman"] > 0.75 and ranking["careless_at_bottom"] >= 0.75


def test_lazy_and_random_annotators_are_estimated_near_a_coin(env):
    crowd = SyntheticCrowdFeedback(env, annotators=10, mix={"oracle": 0.6, "lazy": 0.2, "random": 0.2}, seed=6)
    selector = fitted_selector(env, crowd.request(random_queries(env, 1500, seed=7)), reliability=True)
    estimates = selector.reliabilities()
    careless = [estimates[a] for a, p in crowd.profiles.items() if p != "oracle"]
    honest = [estimates[a] for a, p in crowd.profiles.items() if p == "oracle"]
    assert max(careless) < min(honest)
    assert all(0.3 < e < 0.75 for e in careless)


def test_spearman_of_ties_and_constants():
    assert spearman([0.1, 0.9, 0.8], [0.0, 1.0, 1.0]) == pytest.approx(0.866, abs=1e-3)
    assert spearman([0.2, 0.2], [0.0, 1.0]) is None


def test_a_run_with_synthetic_annotators_reports_each_one(tmp_path):
    run = HuGE(tiny_config(annotators=6, crowd_mix="oracle:0.5,adversarial:0.5", max_env_steps=800), tmp_path)
    summary = run.train()
    rows = summary["annotators"]
    assert {r["profile"] for r in rows} == {"oracle", "adversarial"} and len(rows) <= 6
    assert sum(r["labels"] for r in rows) == summary["labels_used"]
    assert all(0.0 <= r["estimated_reliability"] <= 1.0 for r in rows)
    assert "spearman" in summary["reliability_ranking"]
    resumed = HuGE(tiny_config(annotators=6, crowd_mix="oracle:0.5,adversarial:0.5", max_env_steps=800), tmp_path)
    resumed.load_checkpoint()
    assert resumed.goal_selector.reliabilities() == run.goal_selector.reliabilities()


def test_the_bound_trains_with_the_crowds_true_flips_and_still_reports_fitted_estimates(tmp_path):
    """reliability_given (a benchmark's bound): f and the fold nets believe each annotator's true
    flip (an adversary 1, a lazy or random one 1/2, a careful one 0) from the first update, while
    the reported estimates are still fitted from the answers; without a synthetic crowd it is refused."""
    from trainer.loop import ConfigError

    mix = "oracle:0.5,adversarial:0.25,lazy:0.25"
    run = HuGE(tiny_config(annotators=8, crowd_mix=mix, reliability_given=True, max_env_steps=600), tmp_path)
    run.train()
    selector, profiles = run.goal_selector, run.feedback.profiles
    truth = {"oracle": 0.0, "adversarial": 1.0, "lazy": 0.5}
    believed = selector.relative_flips.cpu().numpy()
    assert selector.annotators and all(believed[i] == truth[profiles[a]] for a, i in selector.annotators.items())
    reported = selector.reliabilities()  # fitted from the answers, not the truth
    assert reported == pytest.approx({a: 1 - selector.estimated_flips[i].item() for a, i in selector.annotators.items()})
    assert any(r not in (0.0, 0.5, 1.0) for r in reported.values())
    for settings in ({"annotators": 0}, {"annotators": 4, "reliability_model": False}):
        with pytest.raises(ConfigError, match="reliability_given takes the true profiles of the synthetic crowd"):
            HuGE(tiny_config(reliability_given=True, **settings), tmp_path / "refused")


def test_disagreement_selection_asks_where_the_ensemble_is_least_sure(tmp_path):
    run = HuGE(tiny_config(query_selection="disagreement", max_env_steps=600), tmp_path)
    assert len(run.goal_selector.nets) == 3
    summary = run.train()
    assert summary["labels_used"] > 0
    pool = run.buffer.recent_states(run.cfg.label_last_trajectories, run.cfg.label_last_steps)
    rng = np.random.default_rng(0)
    pairs = np.array([rng.choice(len(pool), 2, replace=False) for _ in range(200)])
    spread = run.goal_selector.disagreement(pool[pairs[:, 0]], pool[pairs[:, 1]], run.goal)
    assert spread.max() > 0 and spread.shape == (200,)
    queries = run._make_queries()
    asked = run.goal_selector.disagreement(np.stack([q.left_state for q in queries]),
                                           np.stack([q.right_state for q in queries]), run.goal)
    assert asked.min() >= np.median(spread)  # the top of 50 candidates, well above a random pair's
    from trainer.loop import ConfigError

    with pytest.raises(ConfigError, match="selector_ensemble >= 2"):
        HuGE(tiny_config(query_selection="disagreement", selector_ensemble=1), tmp_path / "one")
    with pytest.raises(ConfigError, match="random, disagreement"):
        HuGE(tiny_config(query_selection="best"), tmp_path / "bad")


def test_the_e_step_judges_the_new_pairs_and_the_others_in_turn(env, monkeypatch):
    # judging every pair at every update cost more than f's own training on the Pusher (20k pairs,
    # an update per episode): an update judges the new pairs and, in turn, a bounded number of the others
    import trainer.goal_selector as module

    monkeypatch.setattr(module, "JUDGED_PER_UPDATE", 8)
    crowd = SyntheticCrowdFeedback(env, annotators=5, mix={"oracle": 1.0}, seed=4)
    queries = random_queries(env, 200, seed=6)
    space = env.observation_space
    selector = GoalSelector(space["observation"].low, space["observation"].high, space["desired_goal"].low,
                            space["desired_goal"].high, steps_per_update=2, device=torch.device("cpu"))
    rng = np.random.default_rng(0)
    selector.add(crowd.request(queries[:100]), rng)
    selector.update(rng)
    training = len(selector._tensors(held_out=False)[0])
    assert len(selector.judged) == training > 8  # the first update judges every pair
    sentinel = 0.123456
    turns = 0
    while True:
        selector.judged = torch.full_like(selector.judged, sentinel) if turns == 0 else selector.judged
        before = int((selector.judged == sentinel).sum())
        selector.add(crowd.request(queries[100 + 2 * turns:102 + 2 * turns]), rng)
        new = len(selector._tensors(held_out=False)[0]) - len(selector.judged)
        selector.update(rng)
        assert int((selector.judged == sentinel).sum()) == max(before - 8, 0)  # 8 older ones judged again
        assert not bool((selector.judged[len(selector.judged) - new:] == sentinel).any())  # and every new one
        turns += 1
        if before <= 8:
            break
    assert turns == -(-training // 8)  # each older pair judged again within training / 8 updates
    state = selector.state_dict()
    again = GoalSelector(space["observation"].low, space["observation"].high, space["desired_goal"].low,
                         space["desired_goal"].high, steps_per_update=2, device=torch.device("cpu"))
    again.load_state_dict(state)
    assert torch.equal(again.judged, selector.judged) and again.judge_from == selector.judge_from
