"""One typed experiment config for the trainer. Per-env defaults come from ``envs.registry``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from envs.registry import ENVS
from envs.task import FORMS, is_outside, task_defaults
from trainer.breadcrumbs import Mode


@dataclass
class TrainConfig:
    # ---- what to run --------------------------------------------------------------------------
    env: str = "four_rooms"
    """The env: a shipped one's CLI name (four_rooms, maze, nav2d, ...), or a user's task as
    MODULE:ATTR or gym:ID (envs.task)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of a user's task's constructor (--env-kwargs)."""
    layout: str | None = None
    """ASCII map text for env nav2d."""
    mode: Mode = Mode.HUGE
    """huge (learned goal selector), oracle (true distance), uniform (least visited), gcsl (true goal)."""
    feedback: str = "oracle"
    """oracle (synthetic human), replay:FILE (a labels JSONL file) or crowd (people through the
    server and Redis). Used in mode huge only."""
    experiment: str | None = None
    """crowd: the experiment's name (a URL-safe slug); default ENV-SEED."""
    redis_url: str = "redis://127.0.0.1:6379/0"
    key_prefix: str = "huge"
    server_url: str | None = None
    """crowd: the server, for the label backfill after --resume (needs admin_token)."""
    label_timeout_s: float = 30.0
    """crowd: the longest wait for a batch's answers before training goes on without them."""
    label_silence_s: float = 600.0
    """crowd: after this long without a label while queries wait, the progress line (and a warning)
    says so, with where the labels should come from."""
    seed: int = 0
    max_env_steps: int = 40_000
    """Budget of real environment steps for exploration (evaluation steps are not counted)."""
    max_minutes: float | None = None
    """Optional wall-clock budget: stop (and finish normally) once training has run this long."""
    max_paper_env_steps: int | None = None
    """Optional budget as the reference code counts env steps: its horizon (max_path_length) per
    exploration episode, whatever the episode's real length (summary.json's paper_env_steps)."""
    stop_on_success: bool = False
    """Stop once evaluation success stays >= success_rate_target for success_patience evaluations."""
    success_rate_target: float = 0.9
    success_patience: int = 2
    confirm_success_rate: float = 0.95
    """The stop's confirmation (2 x final_eval_episodes fresh episodes) needs at least this success rate
    (or success_rate_target, if higher): a policy that only just meets the target would pass the streak
    and then fail the independent final evaluation about a third of the time."""

    # ---- exploration (Algorithm 2) --------------------------------------------------------------
    horizon: int | None = None
    """Episode length cap; None takes the env's max_episode_steps."""
    explore_steps: int = 15
    """Random actions after the policy phase (paper: 'Execute pi_random for H timesteps')."""
    sticky_prob: float = 0.5
    """Probability that a random exploration action repeats the previous one."""
    return_greedy_prob: float = 0.0
    """Share of the policy phase's steps (the way to the breadcrumb) that take the greedy action,
    as evaluation does (``policy.greedy_actor()``), instead of one sampled from the policy: the
    reference's ``epsilon_greedy_rollout`` (1 in its 2-D mazes and block tasks, 0.25 in its kitchen,
    0 in its pusher). 0 samples every step; the random exploration after it is unchanged. The 2-D
    maps, a user's included, take 1 (``envs.registry.GREEDY_RETURN``: a sampled way strays over a
    long route); every other task samples, since the greedy way was worse on each one probed (the
    robots got stuck, FetchReach was unsteady). On a task of your own, compare both."""
    random_episodes: int = 10
    """The first episodes act at random only, to fill the buffer."""
    frontier_start: int | None = None
    """Optional frontier schedule: policy phase <= frontier - explore_steps; None = horizon."""
    frontier_rate: int = 0
    frontier_every: int = 100
    stuck_window: int = 3
    """Steps over which 'not moving' means stuck (switch to random exploration)."""
    stuck_threshold: float | None = None
    """None takes the env's stuck_threshold."""

    # ---- breadcrumbs (paper eq. 3) ---------------------------------------------------------------
    temperature: float = 1.0
    """Softmax temperature over -f(s, g); 0 takes the argmin."""
    num_candidates: int = 500
    candidate_trajectories: int = 200
    """Candidates come from the states of this many newest trajectories."""
    true_goal_prob: float = 0.1
    """Probability of commanding the true goal instead of a breadcrumb."""

    # ---- policy (GCSL) -------------------------------------------------------------------------
    policy_hidden: tuple[int, ...] = (256, 256)
    policy_fourier: bool = True
    policy_fourier_scale: float = 1.0
    policy_lr: float = 5e-4
    policy_lr_final: float | None = None
    """Optional linear decay of the policy's learning rate, from policy_lr at env step
    policy_lr_decay_start to this value policy_lr_decay_steps env steps later (None: constant).
    Meant for a greedy policy that swings between solving the task and not late in a run (the
    pusher's tries: BENCHMARKS.md)."""
    policy_lr_decay_start: int = 0
    """Env step at which that decay begins; the rate is policy_lr until then."""
    policy_lr_decay_steps: int | None = None
    """Env steps of that decay; None: until max_env_steps. Give it explicitly when a run may be
    resumed with a larger budget, so that the schedule does not change on the way."""
    policy_batch: int = 100
    policy_updates_per_episode: int = 50
    grad_clip: float = 5.0
    policy_average: float = 0.0
    """Greedy (evaluation) actions from an exponential moving average of the policy's weights with
    this decay per update (0: the last weights)."""
    greedy_avoids_loops: bool = True
    """Greedy acting (evaluation) with a discrete policy never repeats a choice that brought the
    episode back to a state it had already been in: there it takes the most likely action not yet
    taken from that state (trainer.policy.LoopFreeGreedy). False: the plain argmax at every step."""
    buffer_trajectories: int = 20_000

    # ---- goal selector (Bradley-Terry) and feedback ---------------------------------------------
    selector_hidden: tuple[int, ...] = (64, 64)
    selector_fourier: bool = True
    selector_fourier_scale: float = 1.0
    selector_lr: float = 1e-3
    selector_batch: int = 64
    selector_steps: int = 50
    """Gradient steps per goal-selector update (warm-started)."""
    holdout_fraction: float = 0.2
    label_every: int = 5
    """Episodes between label batches."""
    labels_per_batch: int = 5
    label_last_steps: int = 10
    """Pairs come from the last k steps ..."""
    label_last_trajectories: int = 200
    """... of the last m trajectories."""
    noise_std: float = 0.0
    """Oracle: Gaussian noise on each distance (world units)."""
    mistake_prob: float = 0.0
    skip_prob: float = 0.0
    annotators: int = 0
    """Oracle feedback from this many synthetic annotators, each drawn once with a profile of
    crowd_mix and its id on every label it gives (0: one synthetic human, labels without an id)."""
    crowd_mix: str = "oracle:1"
    """The synthetic annotators' profiles, PROFILE:FRACTION,... (oracle, adversarial, lazy, random)."""
    reliability_model: bool = True
    """Learn each annotator's reliability with the goal selector, wherever labels carry annotator ids."""
    reliability_given: bool = False
    """A benchmark's bound, not a way to train: the reliability model's flips are the synthetic
    crowd's true ones (each annotator's profile: an adversary answers backwards, a lazy or random
    one carries nothing) instead of fitted from the answers, so a run shows what a model that knew
    the crowd would save. Needs the synthetic crowd (annotators > 0) and the reliability model."""
    selector_flip_floor: float = 0.0
    """The share of answers the goal selector takes for slips, whoever gave them: its likelihood is
    Bradley-Terry's mixed with its mirror image, (1 - e) BT + e (1 - BT), so an answer f finds very
    unlikely pulls on f little instead of being learnt by heart (0: plain Bradley-Terry). Worth it
    with many labels from one noisy annotator (the Pusher); it costs labels where a few hundred
    decide the run (FourRooms), so it is off by default (BENCHMARKS.md)."""
    query_selection: str = "random"
    """Which pairs to ask: random (pairs of recent states) or disagreement (of query_candidates times as
    many random pairs, those where the goal selector's ensemble disagrees most: B-Pref). Random is the
    default: on FourRooms disagreement saved labels only when they were clean (160 against 200), and
    cost 1.2-2.3x of them under noise, mistakes, adversaries and careless crowds (BENCHMARKS.md)."""
    query_candidates: int = 10
    selector_ensemble: int | None = None
    """Nets in the goal selector (f is their mean); None: 3 with disagreement selection, else 1."""

    # ---- evaluation, logging, checkpoints ---------------------------------------------------------
    eval_every: int = 10
    eval_episodes: int = 10
    final_eval_episodes: int = 20
    checkpoint_every: int = 50
    plot_every: int = 0
    """Rewrite the PNG plots every this many evaluations (0: only at the end); huge up uses 1."""
    device: str = "auto"
    threads: int = 1
    rollout_workers: int = 0
    """RolloutWorker actors on Ray that run the episodes (each with its own env), one round of this
    many exploration episodes at a time; 0 runs them in the trainer's process (trainer/rollouts.py)."""
    ray_address: str | None = None
    """With rollout workers: the Ray cluster to join (HOST:PORT); None: RAY_ADDRESS, else a local
    Ray sized to the machine. Where the run goes, not what it learns (no bench compares it)."""
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def for_env(cls, env: str, **overrides: Any) -> TrainConfig:
        """Field defaults, then the env's defaults (envs.registry; a user's task: envs.task.task_defaults),
        then explicit overrides."""
        if env not in ENVS and not is_outside(env):
            raise KeyError(f"unknown env {env!r}; expected {FORMS}: one of {', '.join(ENVS)}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise KeyError(f"unknown config field(s): {', '.join(unknown)}")
        defaults = ENVS[env].defaults_for(overrides) if env in ENVS else task_defaults(env)
        values = {**defaults, **{k: v for k, v in overrides.items() if v is not None}}
        values["mode"] = Mode(values.get("mode", Mode.HUGE))
        return cls(env=env, **values)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["mode"] = str(self.mode)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["mode"] = Mode(d["mode"])
        for key in ("policy_hidden", "selector_hidden"):
            d[key] = tuple(d[key])
        return cls(**d)
