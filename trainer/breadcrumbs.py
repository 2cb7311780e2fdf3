"""Breadcrumb sampling: which visited state the agent returns to before exploring (paper eq. 3)."""

from __future__ import annotations

from collections.abc import Callable
from enum import StrEnum

import numpy as np


class Mode(StrEnum):
    HUGE = "huge"  # softmax over the learned goal selector
    ORACLE = "oracle"  # the true shaped distance picks the best candidate
    UNIFORM = "uniform"  # LEXA-like frontier: the least-visited candidate
    GCSL = "gcsl"  # no breadcrumbs: always command the true goal


def softmax_sample(scores: np.ndarray, temperature: float, rng: np.random.Generator) -> int:
    """Index drawn with P(i) proportional to exp(-scores[i] / temperature); lower score = likelier."""
    if temperature <= 0:
        return int(np.argmin(scores))
    logits = -np.asarray(scores, np.float64) / temperature
    p = np.exp(logits - logits.max())
    return int(rng.choice(len(p), p=p / p.sum()))


class BreadcrumbSampler:
    """Picks a breadcrumb among candidate states for the commanded goal, according to the mode."""

    def __init__(self, mode: Mode, *, temperature: float, true_goal_prob: float,
                 achieved_goal: Callable[[np.ndarray], np.ndarray]):
        self.mode = Mode(mode)
        self.temperature = temperature
        self.true_goal_prob = true_goal_prob
        self.achieved_goal = achieved_goal

    def sample(self, goal: np.ndarray, candidates: np.ndarray, score: Callable[[np.ndarray, np.ndarray], np.ndarray],
               rng: np.random.Generator) -> np.ndarray:
        """candidates (N, state_dim); score(states, goal) -> (N,) with lower = better (or fewer visits)."""
        if self.mode == Mode.GCSL or len(candidates) == 0 or rng.random() < self.true_goal_prob:
            return np.asarray(goal, np.float32)
        scores = score(candidates, goal)
        if self.mode == Mode.HUGE:
            index = softmax_sample(scores, self.temperature, rng)
        else:  # oracle distance or visit count: the best, ties broken at random
            best = np.flatnonzero(scores == scores.min())
            index = int(rng.choice(best))
        return self.achieved_goal(candidates[index]).astype(np.float32)
