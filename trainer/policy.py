"""The goal-conditioned policy pi(a | s, g), trained by GCSL (supervised on relabelled data).

Discrete action spaces get a softmax policy (cross-entropy on the relabelled actions); continuous
boxes a tanh-squashed Gaussian (negative log-likelihood of the relabelled actions), as in the
reference code's block tasks. ``make_policy`` picks one from the env's action space.

Greedy actions (evaluation) can come from an exponential moving average of the weights
(``average_decay`` > 0, Polyak averaging): the last weights of a GCSL policy can swing between
updates, and the average is the steadier policy to report. An episode's greedy actions come from
``greedy_actor()``; for a discrete policy that is, by default, ``LoopFreeGreedy``: the argmax, except
that a choice which brought the episode back to a state it had been in is not made again there.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from trainer.networks import MLP, adam
from trainer.types import PolicyBatch


def make_policy(action_space: spaces.Space, state_low, state_high, goal_low, goal_high, **kwargs):
    if isinstance(action_space, spaces.Discrete):
        return GoalConditionedPolicy(state_low, state_high, goal_low, goal_high, int(action_space.n), **kwargs)
    if isinstance(action_space, spaces.Box) and len(action_space.shape) == 1:
        kwargs.pop("avoid_loops", None)  # (a continuous action is never repeated exactly: plain greedy)
        return GaussianPolicy(state_low, state_high, goal_low, goal_high, action_space.low, action_space.high, **kwargs)
    raise ValueError(f"the trainer needs a Discrete or a 1-d Box action space, got {action_space}")


class _Policy:
    """What both policies share: the network, Adam with gradient clipping, the weight average."""

    def __init__(self, low, high, out_dim: int, *, hidden, fourier, fourier_scale, lr, grad_clip,
                 average_decay: float, device: torch.device):
        if not 0.0 <= average_decay < 1.0:
            raise ValueError(f"average_decay must be in [0, 1), got {average_decay}")
        self.net = MLP(low, high, out_dim, tuple(hidden), fourier, fourier_scale).to(device)
        self.optimizer = adam(self.net.parameters(), lr=lr)
        self.grad_clip = grad_clip
        self.device = device
        self.average_decay = average_decay
        self.greedy_net = copy.deepcopy(self.net).requires_grad_(False) if average_decay > 0 else self.net

    def set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def _net(self, greedy: bool) -> nn.Module:
        return self.greedy_net if greedy else self.net

    def _step(self, loss: torch.Tensor) -> float:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.net.parameters(), self.grad_clip)
        self.optimizer.step()
        if self.greedy_net is not self.net:
            with torch.no_grad():
                torch._foreach_lerp_(list(self.greedy_net.parameters()), list(self.net.parameters()),
                                     1.0 - self.average_decay)
        return float(loss.detach())

    def greedy_actor(self, averaged: bool = True) -> Callable[[np.ndarray, np.ndarray], Any]:
        """A fresh episode's greedy actor: ``actor(state, goal)`` -> the action, from the weight
        average (evaluation) or, with ``averaged=False``, from the last weights (exploration's way to
        a breadcrumb, which acts with the weights it learns from, as a rollout worker's copy does)."""
        return lambda state, goal: self.greedy_action(state, goal, averaged)

    def greedy_action(self, state: np.ndarray, goal: np.ndarray, averaged: bool = True) -> Any:
        raise NotImplementedError

    def acting_weights(self, greedy: bool) -> dict[str, torch.Tensor]:
        """The weights that act (greedy: the average's), on the CPU, for a rollout worker's copy."""
        return {k: v.detach().cpu() for k, v in self._net(greedy).state_dict().items()}

    def load_acting_weights(self, weights: dict[str, torch.Tensor]) -> None:
        """A rollout worker's copy (built without an average) takes the weights it is sent."""
        self.net.load_state_dict(weights)

    def state_dict(self) -> dict:
        state = {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict()}
        if self.greedy_net is not self.net:
            state["greedy_net"] = self.greedy_net.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.greedy_net is not self.net:
            self.greedy_net.load_state_dict(state.get("greedy_net", state["net"]))


class GoalConditionedPolicy(_Policy):
    """Discrete-action MLP policy; ``update`` is one cross-entropy step on a relabelled batch."""

    def __init__(self, state_low, state_high, goal_low, goal_high, num_actions: int, *,
                 hidden=(256, 256), fourier=True, fourier_scale=1.0, lr=5e-4, grad_clip=5.0,
                 average_decay=0.0, avoid_loops=True, device: torch.device):
        super().__init__(np.concatenate([state_low, goal_low]), np.concatenate([state_high, goal_high]),
                         num_actions, hidden=hidden, fourier=fourier, fourier_scale=fourier_scale, lr=lr,
                         grad_clip=grad_clip, average_decay=average_decay, device=device)
        self.num_actions = num_actions
        self.avoid_loops = avoid_loops

    def probabilities(self, state: np.ndarray, goal: np.ndarray, greedy: bool = False) -> np.ndarray:
        """pi(. | s, g) for one state: (num_actions,); greedy=True: of the averaged weights."""
        x = torch.as_tensor(np.concatenate([state, goal])[None], dtype=torch.float32, device=self.device)
        with torch.inference_mode():
            return torch.softmax(self._net(greedy)(x), dim=-1)[0].cpu().numpy().astype(np.float64)

    def act(self, state: np.ndarray, goal: np.ndarray, rng: np.random.Generator | None) -> int:
        """Sample an action (or the most likely one when rng is None: greedy evaluation)."""
        if rng is None:
            return self.greedy_action(state, goal)
        p = self.probabilities(state, goal)
        return int(min(np.searchsorted(np.cumsum(p), rng.random() * p.sum()), self.num_actions - 1))

    def greedy_action(self, state: np.ndarray, goal: np.ndarray, averaged: bool = True) -> int:
        return int(np.argmax(self.probabilities(state, goal, greedy=averaged)))

    def greedy_actor(self, averaged: bool = True) -> Callable[[np.ndarray, np.ndarray], int]:
        """A fresh episode's greedy actor: ``LoopFreeGreedy`` (or the plain argmax without avoid_loops)."""
        if not self.avoid_loops:
            return super().greedy_actor(averaged)
        return LoopFreeGreedy(lambda state, goal: self.probabilities(state, goal, greedy=averaged))

    def update(self, batch: PolicyBatch) -> float:
        x = torch.as_tensor(np.concatenate([batch.observations, batch.goals], axis=1), device=self.device)
        y = torch.as_tensor(batch.actions, device=self.device)
        return self._step(nn.functional.cross_entropy(self.net(x), y))


class LoopFreeGreedy:
    """One episode's greedy actions that never make the same choice twice from the same state.

    In a deterministic env a deterministic policy that comes back to a state it has been in goes
    round the same loop until the horizon; a push into a wall, which leaves the state as it was, is
    a loop of one step. (FourRooms seed 1 flipped this way: its greedy action at the cell in front
    of the goal room's doorway pushed into the wall for the rest of the episode.) So this actor
    remembers, per exact state of the episode, the actions it took there, and in a state it has
    been in before takes the most likely action it has not taken there yet (all taken: it starts
    that state's list again). Until a state repeats it is the plain argmax, so in a deterministic
    env it only changes an episode that plain greedy acting had already lost to a loop.
    """

    def __init__(self, probabilities: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.probabilities = probabilities
        self.taken: dict[bytes, set[int]] = {}

    def __call__(self, state: np.ndarray, goal: np.ndarray) -> int:
        p = np.array(self.probabilities(state, goal), dtype=np.float64)
        taken = self.taken.setdefault(np.ascontiguousarray(state).tobytes(), set())
        if len(taken) >= len(p):
            taken.clear()
        if taken:
            p[list(taken)] = -np.inf
        action = int(np.argmax(p))
        taken.add(action)
        return action


class GaussianPolicy(_Policy):
    """Continuous-action MLP policy: a tanh-squashed diagonal Gaussian over the action box.

    ``update`` is one step of negative log-likelihood of the relabelled actions (mapped to (-1, 1)
    and through atanh); greedy actions are tanh of the mean."""

    LOG_STD_MIN, LOG_STD_MAX = -6.0, 1.0

    def __init__(self, state_low, state_high, goal_low, goal_high, action_low, action_high, *,
                 hidden=(256, 256), fourier=True, fourier_scale=1.0, lr=5e-4, grad_clip=5.0,
                 average_decay=0.0, device: torch.device):
        self.dim = len(action_low)
        super().__init__(np.concatenate([state_low, goal_low]), np.concatenate([state_high, goal_high]),
                         2 * self.dim, hidden=hidden, fourier=fourier, fourier_scale=fourier_scale, lr=lr,
                         grad_clip=grad_clip, average_decay=average_decay, device=device)
        self.center = (np.asarray(action_high, np.float64) + np.asarray(action_low, np.float64)) / 2
        self.half = (np.asarray(action_high, np.float64) - np.asarray(action_low, np.float64)) / 2

    def _heads(self, x: torch.Tensor, greedy: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self._net(greedy)(x).chunk(2, dim=-1)
        return mean, log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)

    def act(self, state: np.ndarray, goal: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Sample an action (the squashed mean when rng is None: greedy evaluation)."""
        return self._action(state, goal, rng, averaged=rng is None)

    def greedy_action(self, state: np.ndarray, goal: np.ndarray, averaged: bool = True) -> np.ndarray:
        return self._action(state, goal, None, averaged=averaged)

    def _action(self, state: np.ndarray, goal: np.ndarray, rng: np.random.Generator | None, *,
                averaged: bool) -> np.ndarray:
        x = torch.as_tensor(np.concatenate([state, goal])[None], dtype=torch.float32, device=self.device)
        with torch.inference_mode():
            mean, log_std = (t[0].cpu().numpy().astype(np.float64) for t in self._heads(x, averaged))
        pre = mean if rng is None else mean + np.exp(log_std) * rng.standard_normal(self.dim)
        return (self.center + self.half * np.tanh(pre)).astype(np.float32)

    def update(self, batch: PolicyBatch) -> float:
        x = torch.as_tensor(np.concatenate([batch.observations, batch.goals], axis=1), device=self.device)
        unit = (np.asarray(batch.actions, np.float64) - self.center) / self.half
        pre = torch.as_tensor(np.arctanh(np.clip(unit, -0.995, 0.995)), dtype=torch.float32, device=self.device)
        mean, log_std = self._heads(x)
        # Gaussian log-density of atanh(a); the tanh Jacobian does not depend on the parameters
        nll = (0.5 * ((pre - mean) / log_std.exp()) ** 2 + log_std + 0.5 * math.log(2 * math.pi)).sum(-1).mean()
        return self._step(nll)
