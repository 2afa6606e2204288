import dataclasses
import math

import numpy as np
import pytest

from softnav.sim.benchmark import load_episodes
from softnav.sim.env import NavEnv, SceneStore
from softnav.types import LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT


@pytest.fixture()
def env_and_episode(micro_benchmark):
    cfg, data_dir = micro_benchmark
    env = NavEnv(cfg.sim, SceneStore(data_dir / "homes", cfg.sim))
    return env, load_episodes(data_dir, "val_seen")[0], cfg


def test_observations_follow_habitat_keys_and_shapes(env_and_episode):
    env, episode, cfg = env_and_episode
    obs = env.reset(episode)
    assert obs["rgb"].shape == (cfg.sim.height, cfg.sim.width, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (cfg.sim.height, cfg.sim.width, 1) and obs["depth"].dtype == np.float32
    assert obs["semantic"].shape == (cfg.sim.height, cfg.sim.width) and obs["semantic"].dtype == np.int32
    assert np.allclose(obs["gps"], 0.0) and np.allclose(obs["compass"], 0.0)
    assert obs["objectgoal"] == episode.object_category
    assert obs["depth"].min() >= 0.0 and obs["depth"].max() <= cfg.sim.max_depth


def test_unobserved_steps_render_nothing_but_keep_pose(env_and_episode):
    env, episode, _ = env_and_episode
    env.reset(episode)
    obs = env.step(TURN_LEFT, observe=False)
    assert "rgb" not in obs and "depth" not in obs and "semantic" not in obs
    assert obs["compass"][0] == pytest.approx(math.radians(30), abs=1e-5)
    assert obs["pose"].shape == (4, 4)


def test_gps_is_forward_and_right_of_the_start(env_and_episode):
    env, episode, cfg = env_and_episode
    env.reset(episode)
    for _ in range(12):  # find a heading where a forward move succeeds
        before = env.privileged_state()[0]
        obs = env.step(MOVE_FORWARD, observe=False)
        if not np.allclose(env.privileged_state()[0], before):
            break
        env.step(TURN_LEFT, observe=False)
    heading = float(obs["compass"][0])
    forward, right = obs["gps"]
    assert math.hypot(forward, right) == pytest.approx(cfg.sim.forward_step, abs=1e-4)
    assert math.atan2(-right, forward) == pytest.approx(heading, abs=1e-4)


def test_collisions_do_not_slide(env_and_episode):
    env, episode, _ = env_and_episode
    env.reset(episode)
    collided_once = False
    for _ in range(80):
        before = env.privileged_state()[0]
        env.step(MOVE_FORWARD, observe=False)
        after = env.privileged_state()[0]
        if env.collisions and not collided_once:
            collided_once = True
            assert np.allclose(before, after)  # the blocked move left the agent where it was
            break
    assert collided_once, "walking straight for 20 m never hit anything"


def test_episode_ends_at_stop_and_rejects_more_steps(env_and_episode):
    env, episode, _ = env_and_episode
    env.reset(episode)
    env.step(LOOK_UP, observe=False)
    env.step(STOP, observe=False)
    assert env.episode_over and env.stop_called and env.steps == 2
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(MOVE_FORWARD)
    env.reset(episode)
    with pytest.raises(ValueError, match="not one of"):
        env.step(9)


def test_step_budget_ends_the_episode(micro_benchmark):
    cfg, data_dir = micro_benchmark
    sim = dataclasses.replace(cfg.sim, max_steps=5)
    env = NavEnv(sim, SceneStore(data_dir / "homes", sim))
    env.reset(load_episodes(data_dir, "val_seen")[0], observe=False)
    for _ in range(5):
        env.step(TURN_LEFT, observe=False)
    assert env.episode_over and not env.stop_called


def test_a_new_episode_starts_without_the_previous_followers_plan(micro_benchmark):
    cfg, data_dir = micro_benchmark
    env = NavEnv(cfg.sim, SceneStore(data_dir / "homes", cfg.sim))
    episodes = load_episodes(data_dir, "val_seen")
    env.reset(episodes[0], observe=False)
    env.privileged_follower_action(episodes[0].goals[0].position, 0.5)
    assert env._follower is not None
    env.reset(episodes[1], observe=False)
    assert env._follower is None
