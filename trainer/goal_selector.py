"""The goal selector f(s, g): a learned "distance to goal", fitted to comparisons (Bradley-Terry),
with each annotator's reliability learned beside it from the labels alone.

The reliability model: annotator a answers as Bradley-Terry says with probability 1 - e_a and the
other way with probability e_a (a flip probability, as in Dawid-Skene's one-coin model), so

    P(answer) = (1 - e_a) * BT(answer) + e_a * (1 - BT(answer)).

The e_a are fitted by EM, once per update: the E step gives each of a's answers the posterior
probability that it was flipped, the M step sets e_a to their mean with a Beta prior of
PRIOR_LABELS pseudo-answers at the crowd's typical e (an annotator with few answers is taken for a
typical one, until its answers say otherwise). The E step is cross-fitted: each training pair is
judged by one of two small nets (``fold_nets``, trained as f is, each on its own half of the
pairs) that never trained on it. Judged by f itself, an adversary looked honest: f had learnt its
answers by heart (at 200 labels of a crowd with 30% adversaries every e was near 0), so the
adversaries were found only after several hundred labels, and runs needed several times the labels
of runs given the true reliabilities (FourRooms: 1280 and 820 labels against 120 and 260).

Measured against a judge, every e_a also holds the judge's own mistakes, which are the same for
everyone: f then trains on the mixture likelihood with each annotator's flip probability
*relative to the crowd's typical one* (the label-weighted median e_ref; two flips in a row,
e_a = e_ref (1 - r_a) + (1 - e_ref) r_a, give r_a = (e_a - e_ref) / (1 - 2 e_ref)). Out of sample,
the judge is often wrong early (e_ref 0.3-0.45), and 1 / (1 - 2 e_ref) amplifies the noise in an e
from a few dozen answers up to 10x (a careful annotator's r came out at 1). So f trains with r_a's
*excess over a careful annotator's*: E[clip(Y)] - E[clip(Y0)], Y ~ Normal(r_a, s_a), Y0 ~ Normal(0,
s_a), with s_a the standard error of r for an annotator of the typical e with a's number of answers
(and the prior's), in closed form (``expected_clipped``). A careful annotator then sits at 0 on
average, so its answers pull f in full, the frontier's corrections included: with r above 0 the
mixture likelihood is bounded, and an answer f gets badly wrong (P = p, much below r) pulls on it
with a gradient near p / r instead of 1. An annotator who answers backwards is believed backwards
as far as its answers show (about 0.23 at 5 answers, 0.86 at 30), and one whose answers carry
nothing (a coin, or always the same side) goes toward 1/2, where its labels pull f neither way. So a
crowd of careful annotators, or a single one, trains f as plain Bradley-Terry does.

Tried before it (journal), on FourRooms with the labels bench's five seeds, labels to success: the
clipped r less SIGNIFICANCE standard errors (the default until 2026-12-18: careful annotators at
exactly 0, but adversaries too until each had a few dozen answers; 30% adversaries, median 570
against 440 now; the careless crowd 390 both), and r's posterior mean E[clip(Y)] alone (above 0 for
careful annotators too; 690 with adversaries, 840 and 540 on two careless seeds).

What it is worth (2026-12-24): on the Pusher under 30% adversaries, the task (final distance
0.138, against 0.719 for plain Bradley-Terry, whose f learnt the flipped answers by heart); on
FourRooms over ten seeds, no labels (530 to success against plain's 385): a few hundred labels
rank poorly either way, and the adversaries are believed flipped only after a few hundred. Since
the greedy way to the breadcrumb (2026-12-25) FourRooms is solved in 100-400 labels and the model
costs labels there (ten seeds: 470 against 340 with adversaries, 445 against 295 with a careless
crowd, Mann-Whitney p = 0.36 and 0.009), where f given the true flips (``give_flips``, a
benchmark's bound) needs 245 with adversaries: the gap is the adversaries' slow belief. Two
rules that decide sooner (calibration pairs asked five times; an empirical-Bayes prior over r on
a grid) did not help there either (journal).

The reported reliability is 1 - r_a with r_a the point estimate (clipped to [0, 1]), beside an
interval from e_a + and - SIGNIFICANCE standard errors. Early or when the judge is weak (e_ref near
0.45), the point estimate alone can put a careful annotator near 0, which only the interval shows
to be a guess.

The slip floor (``flip_floor``, config ``selector_flip_floor``, default 0): every answer, whoever
gave it, is taken for a slip with this probability, composed with the annotator's relative flip as
two flips in a row. It is for the slips the reliability model cannot see: one annotator (nothing
to weigh it against) or labels without ids. Measured (2026-12-25, journal): with one synthetic
human wrong 20% of the time on the Pusher, plain Bradley-Terry learns the slips by heart (training
accuracy 0.89-0.97 against 0.59-0.64 held out) and ranks 0.65-0.69 of the pairs right; with a floor
of 0.1, 0.83-0.88, and the same pairs answered cleanly lose little (0.92-0.97 against
0.94-0.98). But on FourRooms, where a few hundred labels decide a run and f is underfit rather
than overfit, the floor damps exactly the answers that correct f at the frontier and costs labels
(clean 260 against 200; 20% mistakes 740 against 420), so it is off by default.

Why EM and not gradient: fitted by gradient beside f (an earlier version), the flip probabilities
of a crowd of many annotators with few answers each could outrun f at the start and settle on the
mirror solution (every e near 1, f backwards). The typical annotator is the reference because the
absolute e_a, used directly, damped f's pull from exactly the labels it got wrong: one careful
annotator needed 1.7x the labels of plain Bradley-Terry. The model assumes most labels come from
careful annotators. Labels without an annotator (one oracle, a labels file) count as the typical
annotator's."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from contract.wire import Choice
from trainer.networks import MLP, adam
from trainer.types import Label


def bradley_terry_loss(f_left: torch.Tensor, f_right: torch.Tensor, right_closer: torch.Tensor,
                       flip: torch.Tensor | None = None) -> torch.Tensor:
    """-log P(answer), with P(left closer) = exp(-f_left) / (exp(-f_left) + exp(-f_right)).

    f_* are distances (B,), lower = closer; right_closer is (B,) long, 1 when "right" was chosen.
    ``flip`` (B,): each answer's annotator's flip probability (the reliability model), or None.
    """
    logits = torch.stack([-f_left, -f_right], dim=1)  # (B, 2)
    if flip is None:
        return nn.functional.cross_entropy(logits, right_closer)
    p = torch.softmax(logits, dim=1).gather(1, right_closer[:, None])[:, 0]  # BT's P(the answer given)
    return -torch.log((1 - flip) * p + flip * (1 - p) + 1e-7).mean()


FLIP_PRIOR = 0.1  # a new annotator's e, before any fit: annotators are mostly right
PRIOR_LABELS = 10.0  # the prior's weight, in answers: an annotator's e is pulled toward the crowd's typical one
EM_ROUNDS = 3  # E and M steps per update (cheap: the fold nets are evaluated once)
SIGNIFICANCE = 2.0  # the reported interval: this many standard errors of an annotator's e either side
FOLDS = 2  # the E step's cross-fitting: a training pair's fold is its place among them, modulo FOLDS
FOLD_HIDDEN = (64, 64)  # the fold nets' layers: they only judge answers, f ranks states
JUDGED_PER_UPDATE = 2048  # the E step judges the new pairs and, in turn, this many of the others per update


def expected_clipped(mean: torch.Tensor, sd: torch.Tensor) -> torch.Tensor:
    """E[clip(Y, 0, 1)] for Y ~ Normal(mean, sd), elementwise: E[max(Y, 0)] - E[max(Y - 1, 0)], with
    E[max(Y - k, 0)] = (mean - k) Phi((mean - k) / sd) + sd phi((mean - k) / sd)."""
    normal = torch.distributions.Normal(0.0, 1.0)
    sd = sd.clamp(min=1e-6)

    def above(k: float) -> torch.Tensor:
        z = (mean - k) / sd
        return (mean - k) * normal.cdf(z) + sd * normal.log_prob(z).exp()

    return (above(0.0) - above(1.0)).clamp(0.0, 1.0)


class GoalSelector:
    """Keeps the labelled pairs and trains f on them; ``distances`` scores candidate breadcrumbs."""

    ACCURACY_PAIRS = 1000  # held-out accuracy (a logged metric) is measured on the newest this many

    def __init__(self, state_low, state_high, goal_low, goal_high, *, hidden=(128, 128), fourier=True,
                 fourier_scale=1.0, lr=1e-3, grad_clip=5.0, batch_size=64, steps_per_update=100,
                 holdout_fraction=0.2, reliability: bool = True, ensemble: int = 1, flip_floor: float = 0.0,
                 device: torch.device):
        low = np.concatenate([state_low, goal_low])
        high = np.concatenate([state_high, goal_high])
        # an ensemble of nets (each on its own batches): f is their mean; their disagreement on a
        # pair is how unsure the selector is about it (query_selection = disagreement)
        self.nets = [MLP(low, high, 1, tuple(hidden), fourier, fourier_scale).to(device) for _ in range(ensemble)]
        self.optimizers = [adam(net.parameters(), lr=lr) for net in self.nets]
        # the reliability model's E step: nets that each train on one fold of the pairs and judge the other's
        self.fold_nets = [MLP(low, high, 1, FOLD_HIDDEN, fourier, fourier_scale).to(device)
                          for _ in range(FOLDS if reliability else 0)]
        self.fold_optimizers = [adam(net.parameters(), lr=lr) for net in self.fold_nets]
        self.grad_clip = grad_clip
        self.batch_size = batch_size
        self.steps_per_update = steps_per_update
        self.holdout_fraction = holdout_fraction
        if not 0.0 <= flip_floor < 0.5:
            raise ValueError(f"selector_flip_floor must be in [0, 0.5), got {flip_floor}: it is the share of "
                             "answers f takes for slips, and at 0.5 the answers would carry nothing")
        self.flip_floor = flip_floor
        self.device = device
        # labelled pairs: (left, right, goal, right_closer, held_out, annotator index or -1)
        self.pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray, int, bool, int]] = []
        self.reliability = reliability
        self.annotators: dict[str, int] = {}  # annotator id -> index into the flip probabilities
        self.label_counts: dict[str, int] = {}  # every label each annotator gave, "I don't know" included
        self.flips = torch.zeros(0, device=device)  # e_a against f, by annotator index
        self.relative_flips = torch.zeros(0, device=device)  # r_a as f believes it: the excess over a careful annotator's
        self.estimated_flips = torch.zeros(0, device=device)  # r_a's point estimate (reported)
        self.lower_flips = torch.zeros(0, device=device)  # r_a from e_a - SIGNIFICANCE standard errors
        self.upper_flips = torch.zeros(0, device=device)  # and from e_a + SIGNIFICANCE
        self.given_flips: dict[str, float] = {}  # annotator id -> true relative flip (reliability_given)
        self.skipped = 0
        # the E step's judgements, P(right) by the fold net that did not train on each training pair, and
        # where the next update's turn of re-judging the older ones starts
        self.judged = torch.zeros(0, device=device)
        self.judge_from = 0
        # the pairs as tensors, grown as pairs arrive: {held_out: (pairs seen, tensors or None)}
        self._cached: dict[bool, tuple[int, tuple[torch.Tensor, ...] | None]] = {False: (0, None), True: (0, None)}

    @property
    def net(self) -> nn.Module:
        """The first member of the ensemble (the only one, by default)."""
        return self.nets[0]

    @property
    def num_labels(self) -> int:
        """Answered (left/right) labels held, training and held-out together."""
        return len(self.pairs)

    def add(self, labels: list[Label], rng: np.random.Generator) -> None:
        for label in labels:
            if label.annotator is not None:
                self.label_counts[label.annotator] = self.label_counts.get(label.annotator, 0) + 1
            if label.choice == Choice.UNKNOWN:
                self.skipped += 1
                continue
            held_out = bool(rng.random() < self.holdout_fraction)
            self.pairs.append((label.left_state, label.right_state, label.goal,
                               int(label.choice == Choice.RIGHT), held_out, self._annotator_index(label.annotator)))

    def _annotator_index(self, annotator: str | None) -> int:
        if annotator is None:
            return -1
        if annotator not in self.annotators:
            self.annotators[annotator] = len(self.annotators)
            self.flips = torch.cat([self.flips, torch.full((1,), FLIP_PRIOR, device=self.device)])
            self.relative_flips = torch.cat([self.relative_flips, torch.zeros(1, device=self.device)])
            self.estimated_flips = torch.cat([self.estimated_flips, torch.zeros(1, device=self.device)])
            self.lower_flips = torch.cat([self.lower_flips, torch.zeros(1, device=self.device)])
            self.upper_flips = torch.cat([self.upper_flips, torch.zeros(1, device=self.device)])
        return self.annotators[annotator]

    def give_flips(self, flips: dict[str, float]) -> None:
        """Train f (and the fold nets) with these annotators' relative flips instead of the fitted
        ones: a benchmark's bound (config reliability_given). The reported estimates are still
        fitted from the answers."""
        if not self.reliability:
            raise ValueError("given flips need the reliability model")
        self.given_flips = dict(flips)

    def reliabilities(self) -> dict[str, float]:
        """Each annotator's estimated reliability, 1 - the point estimate of its flip probability
        relative to the crowd's typical annotator (1 until fitted); none without the reliability model."""
        if not self.reliability:
            return {}
        flips = self.estimated_flips.cpu().numpy()
        return {a: float(1.0 - flips[i]) for a, i in self.annotators.items()}

    def reliability_intervals(self) -> dict[str, tuple[float, float]]:
        """Each annotator's reliability from its e + and - SIGNIFICANCE standard errors: (low, high).
        Empty without the reliability model."""
        if not self.reliability:
            return {}
        upper, lower = self.upper_flips.cpu().numpy(), self.lower_flips.cpu().numpy()
        return {a: (float(1.0 - upper[i]), float(1.0 - lower[i])) for a, i in self.annotators.items()}

    def distances(self, states: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """f(s, g) for states (N, state_dim) and one goal: (N,). Lower means closer."""
        goals = np.broadcast_to(np.asarray(goal, np.float32), (len(states), len(goal)))
        x = torch.as_tensor(np.concatenate([states, goals], axis=1), dtype=torch.float32, device=self.device)
        with torch.inference_mode():
            return torch.stack([net(x)[:, 0] for net in self.nets]).mean(0).cpu().numpy()

    def disagreement(self, left: np.ndarray, right: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """For pairs (N, state_dim) x 2 against one goal: the spread (std) over the ensemble's members
        of P(right is closer); 0 with a single net. B-Pref's disagreement sampling asks about the
        pairs where it is largest."""
        if len(self.nets) < 2:
            return np.zeros(len(left))
        goals = np.repeat(np.asarray(goal, np.float32)[None], len(left), axis=0)
        as_t = lambda a: torch.as_tensor(np.asarray(a, np.float32), device=self.device)  # noqa: E731
        with torch.inference_mode():
            p = torch.stack([torch.sigmoid(f_left - f_right) for f_left, f_right in
                             (self._f_pair(as_t(left), as_t(right), as_t(goals), net) for net in self.nets)])
        return p.std(0).cpu().numpy()

    def _tensors(self, held_out: bool):
        """(left, right, goal, right_closer) of the training or held-out pairs, in arrival order.
        Only pairs added since the last call are converted (rebuilding all of them every update
        cost 40 ms at 14k pairs, once per episode on the block tasks)."""
        seen, tensors = self._cached[held_out]
        if seen < len(self.pairs):
            rows = [p for p in self.pairs[seen:] if p[4] == held_out]
            if rows:
                left, right, goal, y, _, who = zip(*rows, strict=True)
                as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=self.device)  # noqa: E731
                new = (as_t(left), as_t(right), as_t(goal), torch.as_tensor(y, device=self.device),
                       torch.as_tensor(who, dtype=torch.long, device=self.device))
                tensors = new if tensors is None else tuple(torch.cat([a, b]) for a, b in zip(tensors, new, strict=True))
            self._cached[held_out] = (len(self.pairs), tensors)
        return tensors

    def _f_pair(self, left: torch.Tensor, right: torch.Tensor, goals: torch.Tensor,
                net: nn.Module | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """f of both sides of a batch of pairs in one forward pass (half the per-call overhead); by
        one member, or the ensemble's mean."""
        x = torch.cat([torch.cat([left, right]), torch.cat([goals, goals])], dim=1)
        both = (net(x) if net is not None else torch.stack([n(x) for n in self.nets]).mean(0))[:, 0]
        return both[: len(left)], both[len(left):]

    def _folds(self, count: int) -> torch.Tensor:
        return torch.arange(count, device=self.device) % FOLDS

    def _fit_flips(self, left, right, goal, y, who) -> None:
        """EM's E and M steps for the flip probabilities e_a, each answer judged by the fold net
        that did not train on it (see the module's docstring); answers without an annotator take
        no part."""
        mine = who >= 0
        if not bool(mine.any()):
            return
        with torch.inference_mode():
            p_right = self._judge(left, right, goal)
            p = torch.where(y[mine] == 1, p_right[mine], 1 - p_right[mine])  # BT's P(the answer given)
            index = who[mine]
            counts = torch.bincount(index, minlength=len(self.flips)).float()
            flips = self.flips
            for _ in range(EM_ROUNDS):
                typical = self._typical(flips, counts)
                e = flips[index]
                flipped = e * (1 - p) / (e * (1 - p) + (1 - e) * p + 1e-12)  # E: P(this answer was flipped)
                total = torch.zeros_like(flips).index_add_(0, index, flipped)
                flips = (typical * PRIOR_LABELS + total) / (PRIOR_LABELS + counts)  # M, with the crowd as prior
            typical = self._typical(flips, counts)
            # r = (e - e_ref) / (1 - 2 e_ref), and its standard error for a typical annotator with
            # this many answers; f believes the excess over a careful annotator's (module docstring)
            spread = 1 - 2 * typical
            mean = (flips - typical) / spread
            sd = torch.sqrt(typical * (1 - typical) / (counts + PRIOR_LABELS)) / spread
            believed = (expected_clipped(mean, sd) - expected_clipped(torch.zeros_like(mean), sd)).clamp(0.0, 1.0)
            lower, point, upper = ((mean + k * SIGNIFICANCE * sd).clamp(0.0, 1.0) for k in (-1, 0, 1))
        # (copied out of inference mode: f's loss needs tensors autograd can save)
        self.flips, self.relative_flips, self.estimated_flips = flips.clone(), believed.clone(), point.clone()
        self.lower_flips, self.upper_flips = lower.clone(), upper.clone()
        if self.given_flips:  # (the annotators in index order; one not given keeps its fitted belief)
            self.relative_flips = torch.tensor([self.given_flips.get(a, float(believed[i]))
                                                for i, a in enumerate(self.annotators)], device=self.device)

    def _judge(self, left, right, goal) -> torch.Tensor:
        """P(right) of every training pair by the fold net that did not train on it. Each update
        judges the pairs added since the last and, in turn, up to JUDGED_PER_UPDATE of the others
        (all of them while there are no more): judging 20k pairs at every update (the Pusher's, one
        per episode) cost more than f's own training, and a judgement a few updates old differs
        little."""
        count, known = len(left), len(self.judged)
        if known <= JUDGED_PER_UPDATE:
            again = torch.arange(known, device=self.device)
        else:
            again = (self.judge_from + torch.arange(JUDGED_PER_UPDATE, device=self.device)) % known
            self.judge_from = int(again[-1]) + 1
        which = torch.cat([again, torch.arange(known, count, device=self.device)])
        judged = torch.cat([self.judged, torch.empty(count - known, device=self.device)])
        folds = self._folds(count)[which]
        for k in range(FOLDS):
            mine = which[folds == k]
            f_left, f_right = self._f_pair(left[mine], right[mine], goal[mine], self.fold_nets[(k + 1) % FOLDS])
            judged[mine] = torch.sigmoid(f_left - f_right)
        self.judged = judged
        return judged

    def _flip(self, who: torch.Tensor, modelled: bool) -> torch.Tensor | None:
        """The flip probability f's likelihood gives each answer: the slip floor every answer has,
        then, with the reliability model, its annotator's relative flip on top (two flips in a row:
        e = floor (1 - r) + (1 - floor) r). Labels without an annotator count as the typical
        annotator's (r = 0). None: plain Bradley-Terry."""
        if not modelled:
            return None if self.flip_floor == 0 else torch.full(who.shape, self.flip_floor, device=self.device)
        r = torch.where(who >= 0, self.relative_flips[who.clamp(min=0)], 0.0)
        return self.flip_floor + (1 - 2 * self.flip_floor) * r

    def _train_fold_nets(self, left, right, goal, y, who, rng: np.random.Generator) -> None:
        """Half of f's steps for each fold net, on its own fold's pairs, with the same likelihood."""
        folds = self._folds(len(y)).cpu().numpy()
        for k, (net, optimizer) in enumerate(zip(self.fold_nets, self.fold_optimizers, strict=True)):
            own = np.flatnonzero(folds == k)
            if not len(own):
                continue
            for _ in range(max(1, self.steps_per_update // 2)):
                idx = torch.as_tensor(own[rng.integers(0, len(own), size=min(self.batch_size, len(own)))],
                                      device=self.device)
                loss = bradley_terry_loss(*self._f_pair(left[idx], right[idx], goal[idx], net), y[idx],
                                          self._flip(who[idx], modelled=True))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), self.grad_clip)
                optimizer.step()

    @staticmethod
    def _typical(flips: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """The crowd's typical annotator's e: the label-weighted median (below 1/2, or f would be
        backwards)."""
        order = torch.argsort(flips)
        middle = torch.searchsorted(torch.cumsum(counts[order], 0), counts.sum() / 2)
        return flips[order[middle.clamp(max=len(order) - 1)]].clamp(max=0.45)

    def update(self, rng: np.random.Generator) -> dict[str, float]:
        """Warm-started training on all training pairs; returns loss and held-out accuracy."""
        train = self._tensors(held_out=False)
        if train is None:
            return {}
        left, right, goal, y, who = train
        modelled = self.reliability and len(self.annotators) > 0
        if modelled:
            self._fit_flips(left, right, goal, y, who)  # (judged by the fold nets as they were)
            self._train_fold_nets(left, right, goal, y, who, rng)
        losses = []
        for _ in range(self.steps_per_update):
            loss = torch.zeros((), device=self.device)
            for net in self.nets:  # each member on its own batch
                idx = torch.as_tensor(rng.integers(0, len(y), size=min(self.batch_size, len(y))), device=self.device)
                loss = loss + bradley_terry_loss(*self._f_pair(left[idx], right[idx], goal[idx], net), y[idx],
                                                 self._flip(who[idx], modelled))
            loss = loss / len(self.nets)
            for optimizer in self.optimizers:
                optimizer.zero_grad(set_to_none=True)
            loss.backward()
            for net, optimizer in zip(self.nets, self.optimizers, strict=True):
                nn.utils.clip_grad_norm_(net.parameters(), self.grad_clip)
                optimizer.step()
            losses.append(float(loss.detach()))
        metrics = {"loss": float(np.mean(losses))}
        held = self._tensors(held_out=True)
        if held is not None:
            with torch.inference_mode():  # on the newest held-out pairs: the cost stays flat as labels grow
                h_left, h_right, h_goal, h_y, _ = (t[-self.ACCURACY_PAIRS:] for t in held)
                f_left, f_right = self._f_pair(h_left, h_right, h_goal)
                metrics["accuracy"] = float(((f_right < f_left).long() == h_y).float().mean())
        return metrics

    def state_dict(self) -> dict:
        return {"nets": [net.state_dict() for net in self.nets],
                "optimizers": [optimizer.state_dict() for optimizer in self.optimizers],
                "fold_nets": [net.state_dict() for net in self.fold_nets],
                "fold_optimizers": [optimizer.state_dict() for optimizer in self.fold_optimizers],
                "pairs": list(self.pairs), "skipped": self.skipped, "annotators": dict(self.annotators),
                "label_counts": dict(self.label_counts), "flips": self.flips.cpu(),
                "relative_flips": self.relative_flips.cpu(), "estimated_flips": self.estimated_flips.cpu(),
                "lower_flips": self.lower_flips.cpu(), "upper_flips": self.upper_flips.cpu(),
                "judged": self.judged.cpu(), "judge_from": self.judge_from}

    def load_state_dict(self, state: dict) -> None:
        nets = state["nets"] if "nets" in state else [state["net"]]  # older checkpoints: one net
        optimizers = state["optimizers"] if "optimizers" in state else [state["optimizer"]]
        if len(nets) != len(self.nets):
            raise ValueError(f"the checkpoint's goal selector has {len(nets)} nets, this run's {len(self.nets)}")
        for net, optimizer, net_state, optimizer_state in zip(self.nets, self.optimizers, nets, optimizers, strict=True):
            net.load_state_dict(net_state)
            optimizer.load_state_dict(optimizer_state)
        # (checkpoints before the cross-fitted E step have no fold nets: theirs start afresh)
        for net, optimizer, net_state, optimizer_state in zip(self.fold_nets, self.fold_optimizers,
                                                               state.get("fold_nets", []),
                                                               state.get("fold_optimizers", []), strict=False):
            net.load_state_dict(net_state)
            optimizer.load_state_dict(optimizer_state)
        self.pairs = [p if len(p) == 6 else (*p, -1) for p in state["pairs"]]  # older checkpoints: no annotators
        self.skipped = state["skipped"]
        self.annotators = dict(state.get("annotators", {}))
        self.label_counts = dict(state.get("label_counts", {}))
        if "flips" in state:
            flips = torch.as_tensor(state["flips"])
        else:  # checkpoints of the gradient-fitted model kept logits
            flips = torch.sigmoid(torch.as_tensor(state.get("flip_logits", torch.zeros(0))).detach())
        self.flips = flips.to(self.device).clone()
        # checkpoints of the earlier models used the absolute flips; the next update refits both
        self.relative_flips = torch.as_tensor(state.get("relative_flips", flips)).to(self.device).clone()
        # (checkpoints before the unpenalised estimate reported the penalised one)
        self.estimated_flips = torch.as_tensor(state.get("estimated_flips", self.relative_flips)).to(self.device).clone()
        # (checkpoints before the excess rule trained f with the interval's lower end)
        self.lower_flips = torch.as_tensor(state.get("lower_flips", self.relative_flips)).to(self.device).clone()
        self.upper_flips = torch.as_tensor(state.get("upper_flips", self.estimated_flips)).to(self.device).clone()
        # (checkpoints before the judgements were kept: the next update judges every pair)
        self.judged = torch.as_tensor(state.get("judged", torch.zeros(0))).to(self.device).clone()
        self.judge_from = int(state.get("judge_from", 0))
        self._cached = {False: (0, None), True: (0, None)}
