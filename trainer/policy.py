"""The goal-conditioned policy pi(a | s, g), trained by GCSL (supervised on relabelled data)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from trainer.networks import MLP, adam
from trainer.types import PolicyBatch


class GoalConditionedPolicy:
    """Discrete-action MLP policy; ``update`` is one cross-entropy step on a relabelled batch."""

    def __init__(self, state_low, state_high, goal_low, goal_high, num_actions: int, *,
                 hidden=(256, 256), fourier=True, fourier_scale=1.0, lr=5e-4, grad_clip=5.0,
                 device: torch.device):
        low = np.concatenate([state_low, goal_low])
        high = np.concatenate([state_high, goal_high])
        self.net = MLP(low, high, num_actions, tuple(hidden), fourier, fourier_scale).to(device)
        self.optimizer = adam(self.net.parameters(), lr=lr)
        self.grad_clip = grad_clip
        self.device = device
        self.num_actions = num_actions

    def probabilities(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """pi(. | s, g) for one state: (num_actions,)."""
        x = torch.as_tensor(np.concatenate([state, goal])[None], dtype=torch.float32, device=self.device)
        with torch.inference_mode():
            return torch.softmax(self.net(x), dim=-1)[0].cpu().numpy().astype(np.float64)

    def act(self, state: np.ndarray, goal: np.ndarray, rng: np.random.Generator | None) -> int:
        """Sample an action (or the most likely one when rng is None: greedy evaluation)."""
        p = self.probabilities(state, goal)
        if rng is None:
            return int(np.argmax(p))
        return int(min(np.searchsorted(np.cumsum(p), rng.random() * p.sum()), self.num_actions - 1))

    def update(self, batch: PolicyBatch) -> float:
        x = torch.as_tensor(np.concatenate([batch.observations, batch.goals], axis=1), device=self.device)
        y = torch.as_tensor(batch.actions, device=self.device)
        loss = nn.functional.cross_entropy(self.net(x), y)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.net.parameters(), self.grad_clip)
        self.optimizer.step()
        return float(loss.detach())

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
