"""A user's own task (issue 19): by import path or Gymnasium id, through the trainer, the CLI's
checks, and the real server."""

import json
import textwrap

import mujoco
import numpy as np
import pytest
from typer.testing import CliRunner

from envs import make_env
from envs.robotics import FETCH_CAMERA, IMAGE_SIZE, FetchTask, PointMazeTask, hide_mocap_marks
from envs.task import OutsideTask, TaskError, load_task
from huge.cli import app
from trainer.config import TrainConfig
from trainer.loop import HuGE

REACHER = "examples.reacher:ReacherEnv"
runner = CliRunner()


def test_the_tutorials_task_by_import_path_trains_to_success(tmp_path):
    """docs/own-task.md's first command, in small: the plain Gymnasium env is adapted (its state
    carries the fingertip, its achieved goal) and HuGE with the synthetic human solves it."""
    cfg = TrainConfig.for_env(REACHER, max_env_steps=15_000, stop_on_success=True, seed=0)
    summary = HuGE(cfg, tmp_path / "run").train()
    assert summary["solved"], summary
    assert summary["env"] == REACHER and summary["labels_used"] > 0


def test_the_tasks_constructor_arguments_come_from_env_kwargs():
    env = make_env(REACHER, cup=[0.3, 0.6])
    obs, _ = env.reset(seed=0)
    assert isinstance(env, OutsideTask) and np.allclose(obs["desired_goal"], [0.3, 0.6])
    assert obs["observation"].shape == (4,), "the joint angles, then the fingertip"
    np.testing.assert_allclose(env.achieved_goal(obs["observation"]), obs["achieved_goal"])
    goal = env.goal_state(obs["desired_goal"])
    assert env.is_success(goal, obs["desired_goal"]) and env.goal_distance(goal, obs["desired_goal"]) < 1e-5
    assert env.render_state(obs["observation"], obs["desired_goal"]).shape == (256, 256, 3)


@pytest.fixture
def live_painter():
    """Makes the env ``task`` steps, drawing itself (as a user would watch it) with the same camera;
    closed after the test (a GL context left to the interpreter's exit can crash it)."""
    made = []

    def make(task, **kwargs):
        made.append(load_task(task, {"render_mode": "rgb_array", "width": IMAGE_SIZE, "height": IMAGE_SIZE, **kwargs}))
        return made[-1]

    yield make
    for task in made:
        task.close()


def test_pointmaze_draws_a_stored_state_as_it_looked_live(live_painter):
    task = live_painter("gym:PointMaze_UMaze-v3")
    assert isinstance(task, PointMazeTask)
    task.env.point_env.mujoco_renderer.default_cam_config = task.camera()  # the pictures' camera: from above
    obs, _ = task.reset(seed=3)
    for _ in range(25):
        obs, *_ = task.step(task.action_space.sample())
    stored = obs["observation"].astype(np.float32)  # as the replay buffer keeps it
    # (MuJoCo's body positions after a step are those from before its last substep: brought up to
    # the state first, as any picture of the state should be)
    mujoco.mj_forward(task.env.point_env.model, task.env.point_env.data)
    live = task.env.render()
    drawn = task.render_state(stored, obs["desired_goal"])
    assert drawn.shape == live.shape == (IMAGE_SIZE, IMAGE_SIZE, 3)
    assert np.mean(drawn != live) < 0.001, "the stored state's picture is the live one"
    other = task.render_state(stored + np.array([0.5, 0, 0, 0], np.float32), obs["desired_goal"])
    assert np.mean(other != live) > 0.001, "and another state's is not"


def test_fetch_draws_a_stored_state_as_it_looked_live(live_painter):
    task = live_painter("gym:FetchPush-v4", default_camera_config=FETCH_CAMERA)
    assert isinstance(task, FetchTask) and task.observation_space["observation"].shape == (25 + task.nq,)
    hide_mocap_marks(task.env.model)  # as the pictures do: the hand's target is not part of the task
    obs, _ = task.reset(seed=1)
    for _ in range(15):
        obs, *_ = task.step(task.action_space.sample())
    stored = obs["observation"].astype(np.float32)
    live = task.env.render()
    drawn = task.render_state(stored, obs["desired_goal"])
    assert np.mean(drawn != live) < 0.001
    np.testing.assert_allclose(task.achieved_goal(stored), obs["achieved_goal"], atol=1e-6)
    assert task.goal_distance(stored, obs["desired_goal"]) == pytest.approx(
        float(np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"])), abs=1e-5)


def test_pointmaze_distance_goes_round_the_wall():
    """U-maze: from the bottom-left to the top-left the straight line crosses the wall; the
    shortest path goes round by the right."""
    task = make_env("gym:PointMaze_UMaze-v3")
    bottom_left, top_left = np.array([-1.0, -1.0, 0, 0], np.float32), np.array([-1.0, 1.0])
    straight = 2.0
    path = task.goal_distance(bottom_left, top_left)
    # round the wall's end at (0.5, +-0.5): 1.58 + 1 + 1.58 = 4.16, within the grid's 10%
    assert 4.16 <= path < 4.16 * 1.1, path
    assert path > 2 * straight
    near = task.goal_distance(np.array([-0.8, 1.0, 0, 0], np.float32), top_left)
    assert near == pytest.approx(0.2, abs=1e-6), "the straight line within a cell"
    across = task.goal_distance(np.array([-0.3, 1.2, 0, 0], np.float32), top_left)  # the next cell, in sight
    assert across == pytest.approx(np.hypot(0.7, 0.2), abs=1e-5), "the straight line where nothing is in between"
    states = np.array([[-1.0, -1.0, 0, 0], [-0.3, 1.2, 0, 0]], np.float32)
    np.testing.assert_allclose(task.goal_distances(states, top_left), [path, across])
    assert task.is_success(np.array([-0.7, 1.0, 0, 0], np.float32), top_left)


@pytest.fixture
def bad_tasks(tmp_path, monkeypatch):
    (tmp_path / "badtasks.py").write_text(textwrap.dedent('''
        import gymnasium as gym
        import numpy as np

        NOT_AN_ENV = 42

        def not_an_env():
            return "a string"

        class FlatEnv(gym.Env):  # a Box observation: no goals
            observation_space = gym.spaces.Box(-1, 1, (2,))
            action_space = gym.spaces.Discrete(2)

        class InfiniteActions(gym.Env):
            observation_space = gym.spaces.Dict({k: gym.spaces.Box(-1, 1, (2,)) for k in
                                                 ("observation", "achieved_goal", "desired_goal")})
            action_space = gym.spaces.Box(-np.inf, np.inf, (2,))

        class NoPictures(gym.Env):  # a goal env without render_state
            observation_space = gym.spaces.Dict({k: gym.spaces.Box(-1, 1, (2,)) for k in
                                                 ("observation", "achieved_goal", "desired_goal")})
            action_space = gym.spaces.Discrete(2)

            def reset(self, *, seed=None, options=None):
                zero = np.zeros(2, np.float32)
                return {"observation": zero, "achieved_goal": zero, "desired_goal": zero + 0.5}, {}

            def step(self, action):
                return self.reset()[0], 0.0, False, False, {}
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


@pytest.mark.parametrize(("env", "extra", "says"), [
    ("nosuchmodule:Env", [], "module 'nosuchmodule' does not import"),
    ("badtasks:Missing", [], "has no attribute 'Missing'"),
    ("badtasks:NOT_AN_ENV", [], "not an env class or a factory"),
    ("badtasks:not_an_env", [], "returned a str, not a gymnasium.Env"),
    ("badtasks:FlatEnv", [], "observations must be a Dict of observation, achieved_goal, desired_goal"),
    ("badtasks:NoPictures", ["--feedback", "crowd"], "oracle or replay:FILE, which need no pictures"),
    ("gym:NoSuchTask-v0", [], "is not in Gymnasium's registry"),
    ("badtasks:InfiniteActions", [], "a Box action space needs finite bounds"),
    ("gymnasium_robotics.envs.fetch.reach:MujocoFetchReachEnv", [], "was made without Gymnasium's registry"),
    ("examples.reacher:ReacherEnv", ["--env-kwargs", "[1, 2]"], "--env-kwargs must be a JSON object"),
    ("examples.reacher:ReacherEnv", ["--env-kwargs", '{"size": 3}'], "could not be constructed"),
    ("four rooms", [], "is not a shipped name"),
])
def test_a_task_that_cannot_be_used_is_one_clear_line_and_exit_2(bad_tasks, tmp_path, env, extra, says):
    result = runner.invoke(app, ["train", "--env", env, *extra, "--out", str(tmp_path / "run"), "--quiet",
                                 "--max-env-steps", "100"])
    assert result.exit_code == 2, result.output
    assert says in " ".join(result.output.split()) and "Traceback" not in result.output
    assert not (tmp_path / "run" / "summary.json").exists(), "nothing started"


def test_a_task_without_pictures_still_trains_with_the_synthetic_human(bad_tasks, tmp_path):
    cfg = TrainConfig.for_env("badtasks:NoPictures", max_env_steps=300, eval_episodes=1, final_eval_episodes=1,
                              policy_updates_per_episode=2, selector_steps=2)
    summary = HuGE(cfg, tmp_path / "run").train()
    assert summary["env_steps"] >= 300
    with pytest.raises(TaskError, match="need no pictures"):
        make_env("badtasks:NoPictures").render_state(np.zeros(4), np.zeros(2))


def test_a_query_of_an_outside_task_is_leased_and_its_images_served_by_the_real_server():
    from io import BytesIO

    from PIL import Image
    from sqlalchemy import select

    from server.models import Experiment
    from tests.utils.api import service_context
    from trainer.queries import seed_queries

    with service_context(lease_seconds=30.0) as service:
        sent = seed_queries(service.broker, experiment="reacher", env_name=REACHER, env_kwargs={"cup": [0.2, 0.8]},
                            count=3)
        assert sent == 3
        annotator = service.new_annotator()
        got = annotator.get("/api/v1/experiments/reacher/queries/next")
        assert got.status_code == 200, got.text
        body = got.json()
        for which in ("goal", "left", "right"):
            image = annotator.get(body[f"{which}_image_url"])
            assert image.status_code == 200 and image.headers["content-type"] == "image/png"
            assert Image.open(BytesIO(image.content)).size == (256, 256)
        posted = annotator.post(f"/api/v1/queries/{body['query_id']}/label", json={"choice": "left"})
        assert posted.status_code == 201
        with service.app.state.sessions() as session:
            assert session.scalar(select(Experiment.env).where(Experiment.name == "reacher")) == REACHER


def test_the_yaml_config_names_the_task_and_its_arguments(tmp_path):
    config = tmp_path / "task.yaml"
    config.write_text(f"env: {REACHER}\nenv_kwargs:\n  cup: [0.3, 0.6]\nmax_env_steps: 200\n")
    result = runner.invoke(app, ["train", "--config", str(config), "--out", str(tmp_path / "run"), "--quiet",
                                 "--max-env-steps", "200", "--set", "eval_episodes=1", "--set", "final_eval_episodes=1"])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["env"] == REACHER and summary["config"]["env_kwargs"] == {"cup": [0.3, 0.6]}
