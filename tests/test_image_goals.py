"""Image goals through the visual backbone: the pooled features, the ridge map and its fit on train
homes, the one-token instruction, and an encoder agent that reads the image instead of the name."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from test_agents_3d_policy import SMALL, _encoder, _view

from softnav.config import ConfigError, load_config
from softnav.encoders.config import ImageGoalConfig, VisualConfig
from softnav.encoders.image_goal import ImageGoalMap, image_goal_dir, pool_grid
from softnav.encoders.scene import SceneEncoder
from softnav.encoders.text import TextEncoder
from softnav.encoders.visual import VisualStream
from softnav.evaluate.agents import AgentError, build_agent
from softnav.evaluate.tables import agent_label
from softnav.policy.agents import StopRule, ThreeDPolicyAgent, load_image_goal_map
from softnav.policy.scene_encoding import FrozenSceneEncoder, ImageGoalSceneEncoder, goal_name, view_features
from softnav.sim.env import make_env
from softnav.sim.episode_files import StoredImageGoal, read_split_image_goals
from softnav.sim.image_goals import render_image_goal
from softnav.sim.multigoal import task_root
from softnav.sim.task import GOAT
from softnav.train import image_goals as fit
from softnav.types import ImageGoal

VISUAL = VisualConfig(hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32, image_height=32,
                      image_width=16, compression_channels=8, lm_width=16)  # fmt: skip


@pytest.fixture(scope="module")
def text() -> TextEncoder:
    return TextEncoder()


def _map(text_dim: int = 384, seed: int = 0) -> ImageGoalMap:
    model = ImageGoalMap(VisualStream(VISUAL), ImageGoalConfig(), text_dim)
    rng = np.random.default_rng(seed)
    f = model.feature_dim
    model.set_map(
        rng.normal(size=f), rng.uniform(0.5, 2.0, f), rng.normal(size=(f, text_dim)), rng.normal(size=text_dim)
    )
    return model


def _image(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(48, 27, 3), dtype=np.uint8)


def test_pooling_reads_the_whole_frame_and_its_centre() -> None:
    grid = torch.zeros(1, 1, 4, 4)
    grid[0, 0, 1:3, 1:3] = torch.tensor([[1.0, 3.0], [1.0, 3.0]])
    pooled = pool_grid(grid, centre_fraction=0.5)[0]
    spread = float(torch.tensor([0.0] * 12 + [1, 3, 1, 3]).std(unbiased=False))
    assert pooled.tolist() == pytest.approx([8.0 / 16, spread, 2.0, 1.0])  # frame mean, spread; centre's
    with pytest.raises(ValueError, match=r"patch grid must be \(B, C, h, w\)"):
        pool_grid(torch.zeros(4, 4), 0.5)


def test_the_ridge_map_recovers_a_linear_rule_and_retrieval_scores_it() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 6)) * rng.uniform(0.1, 10.0, 6) + 3.0
    truth = rng.normal(size=(6, 5))
    y = x @ truth + 1.5
    mean, scale, weight, bias = fit.fit_ridge(x, y, 1e-9)
    np.testing.assert_allclose(((x - mean) / scale) @ weight + bias, y, atol=1e-5)
    shrunk = fit.fit_ridge(x, y, 10.0)[2]
    assert np.linalg.norm(shrunk) < 0.5 * np.linalg.norm(weight)  # the penalty is per sample: strong here
    names, states = ["a", "b", "c"], np.eye(3)
    scores = fit.retrieval(np.array([[1.0, 0.1, 0], [0, 0.2, 1.0], [0.9, 1.0, 0]]), np.array(["a", "b", "b"]), names,
                           states)  # fmt: skip
    assert scores == {"top1": pytest.approx(2 / 3), "top5": 1.0}


def test_the_map_round_trips_and_gives_a_one_token_instruction(tmp_path) -> None:
    model = _map()
    image = _image()
    goal = model.text_features(image)
    assert goal.states.shape == (1, 1, 384) and goal.mask.tolist() == [[True]]
    torch.testing.assert_close(goal.pooled[0], torch.nn.functional.normalize(goal.states[0, 0], dim=0))
    assert float(goal.pooled.norm()) == pytest.approx(1.0)
    model.save_pretrained(tmp_path / "map")
    again = ImageGoalMap.from_pretrained(tmp_path / "map")
    torch.testing.assert_close(again.embed(image), model.embed(image))
    assert not torch.allclose(model.embed(_image(1)), model.embed(image))  # the image decides, not a constant
    with pytest.raises(
        FileNotFoundError, match=r"lacks image_goal_config\.json; fit one with `softnav train image-goals`"
    ):
        ImageGoalMap.from_pretrained(tmp_path)
    with pytest.raises(ValueError, match=r"weight has shape \(3,\), expected"):
        model.set_map(np.zeros(model.feature_dim), np.ones(model.feature_dim), np.zeros(3), np.zeros(384))


def test_the_encoder_reads_an_image_goal_from_its_image_alone(text: TextEncoder) -> None:
    encoder = _encoder(text)
    image_goals = _map()
    reads = ImageGoalSceneEncoder(encoder, image_goals)
    plain = FrozenSceneEncoder(encoder)
    view = _view(3, 4)
    named = plain.encode_view(view, naming=True)
    torch.testing.assert_close(reads.encode_view(view, naming=True).tokens.embeddings, named.tokens.embeddings)
    image = _image()
    with_image = dataclasses.replace(view, goal_image=image)
    other_name = dataclasses.replace(with_image, instruction="sofa")
    seen = reads.encode_view(with_image, naming=True)
    # the image's features condition the encoder, the name is not read at all
    _, expected = encoder.encode_features(view_features(view, SMALL.features), "chair",
                                          text=image_goals.text_features(image))  # fmt: skip
    np.testing.assert_allclose(seen.heads.grounding_probs,
                               torch.sigmoid(expected.grounding_logits[0, :4]).numpy(), rtol=1e-5)  # fmt: skip
    np.testing.assert_allclose(reads.encode_view(other_name, naming=True).heads.grounding_probs,
                               seen.heads.grounding_probs)  # fmt: skip
    assert not np.allclose(seen.heads.grounding_probs, named.heads.grounding_probs)
    assert seen.heads.naming_probs.shape == (4,) and np.all(
        (seen.heads.naming_probs > 0) & (seen.heads.naming_probs < 1)
    )
    # an image goal names nothing: the trained names' rule judges it, never the novel-name rule
    assert goal_name(reads, with_image) is None and goal_name(plain, with_image) == "chair"
    assert StopRule().novel_rule(reads, None) is None
    assert ThreeDPolicyAgent(reads).decide(with_image) is not None
    with pytest.raises(ValueError, match=r"predicts 16-d text states, the encoder reads 384-d"):
        ImageGoalSceneEncoder(encoder, _map(text_dim=16))


def test_naming_an_embedding_is_naming_the_name_it_embeds(text: TextEncoder) -> None:
    encoder = _encoder(text)
    feats = view_features(_view(2, 5), SMALL.features)
    _, out = encoder.encode_features(feats, "armchair")
    by_name = encoder.naming_probs(out, "armchair")  # not a training name
    by_embedding = encoder.naming_probs(out, "ignored", embedding=text.encode(["armchair"])[0])
    torch.testing.assert_close(by_embedding, by_name)
    # a training name's embedding is still a new entry: an image is never a training name
    assert not torch.allclose(encoder.naming_probs(out, "x", embedding=text.encode(["chair"])[0]),
                              encoder.naming_probs(out, "chair"))  # fmt: skip


def test_every_stored_image_goal_is_read_and_rendered_as_the_agent_gets_it(micro_tasks) -> None:
    cfg, data_dir = micro_tasks
    stored = read_split_image_goals(task_root(data_dir, "goat"), "val_seen")
    keyed = {(g.scene_id, g.object_id, g.index): g.goal for g in stored}
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=GOAT)
    checked = 0
    for episode in GOAT.episodes(data_dir, "val_seen"):
        for index, sub in enumerate(episode.subtasks):
            if sub.goal_type != "image":
                continue
            assert sub.image in keyed.values()  # every goal an episode uses is among the stored ones
            obs = env.reset(episode, observe=False)
            while obs["subtask"] < index:
                obs = env.step(0, observe=False)
            rendered = render_image_goal(env.scene.renderer, sub.image, cfg.sim.width, cfg.sim.height)
            np.testing.assert_array_equal(rendered, obs["instance_imagegoal"])
            checked += 1
            break
    if not checked:
        pytest.skip("no image sub-task in these episodes")
    assert len({g.scene_id for g in stored}) >= 1 and all(isinstance(g.goal, ImageGoal) for g in stored)


def _fake_goals(homes: int = 5, per_home: int = 24) -> list[StoredImageGoal]:
    names = ["chair", "bed", "sink", "lamp"]
    goal = ImageGoal((0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), 42.0, (320, 180), 0.5, 0.5)
    return [StoredImageGoal(f"train-{h:03d}", names[i % 4], f"{names[i % 4]}_{i}", 0, goal)
            for h in range(homes) for i in range(per_home)]  # fmt: skip


def test_the_fit_chooses_its_penalty_on_held_out_homes_and_resumes(tmp_path, monkeypatch, text) -> None:
    """The fit end to end on stand-in features (each category's own direction plus noise): it
    learns the rule, chooses on held-out train homes, writes a map that loads, and a second run
    reads the summary back instead of fitting again."""
    SceneEncoder(SMALL, text).save_pretrained(tmp_path / "enc")
    goals = _fake_goals()
    monkeypatch.setattr(fit, "read_split_image_goals", lambda root, split: goals)
    rendered: list[str] = []

    def features(chunk, model, sim, data_dir):
        rendered.append(chunk[0].scene_id)
        rng = np.random.default_rng(len(rendered))
        base = np.zeros((len(chunk), model.feature_dim), dtype=np.float32)
        for row, g in enumerate(chunk):
            base[row, ["chair", "bed", "sink", "lamp"].index(g.category)] = 5.0
        base[:, :8] += rng.normal(scale=0.5, size=(len(chunk), 8)).astype(np.float32)
        return base  # the other features are constant: the rule has fewer unknowns than goals

    monkeypatch.setattr(fit, "home_features", features)
    cfg = load_config("micro")
    args = (cfg.image_goal, cfg.sim, cfg.visual, cfg.seed, tmp_path / "data", tmp_path / "enc", tmp_path / "out")
    summary = fit.fit_image_goals(*args, progress=False)
    assert len(rendered) == 5 and summary["goals"] == len(goals) and summary["names"] == 4
    assert summary["held_out_homes"] and set(summary["held_out"]) == {str(r) for r in cfg.image_goal.ridges}
    assert summary["held_out"][str(summary["chosen_ridge"])]["top1"] > 0.9 > summary["majority_top1"]
    out_map = image_goal_dir(tmp_path / "out")
    assert not (out_map / fit.CACHE_SUBDIR).exists() and (tmp_path / "out" / "scene_encoder_config.json").is_file()
    assert load_image_goal_map(tmp_path / "out").text_dim == 384
    assert not image_goal_dir(tmp_path / "enc").exists()  # the encoder it copied is unchanged
    again = fit.fit_image_goals(*args, progress=False)
    assert again == summary and len(rendered) == 5


def test_a_killed_fit_renders_only_the_homes_it_had_not_cached(tmp_path, monkeypatch) -> None:
    goals = _fake_goals(homes=3, per_home=4)
    model = ImageGoalMap(VisualStream(VISUAL), ImageGoalConfig(), 384)
    calls: list[str] = []
    kill_in: list[str] = ["train-001"]

    def features(chunk, model, sim, data_dir):
        calls.append(chunk[0].scene_id)
        if chunk[0].scene_id in kill_in:
            raise KeyboardInterrupt  # killed while this home is rendered
        return np.full((len(chunk), model.feature_dim), float(len(calls)), dtype=np.float32)

    monkeypatch.setattr(fit, "home_features", features)
    cache = tmp_path / "cache"
    with pytest.raises(KeyboardInterrupt):
        fit.collect(goals, model, None, tmp_path, cache, progress=False)
    assert sorted(p.name for p in cache.iterdir()) == ["train-000.npy"]  # nothing half-written
    calls.clear()
    kill_in.clear()
    out = fit.collect(goals, model, None, tmp_path, cache, progress=False)
    assert calls == ["train-001", "train-002"] and out[:4].max() == 1.0  # the first home from its cache
    np.save(cache / "train-001.npy", np.zeros((1, model.feature_dim), dtype=np.float32))
    with pytest.raises(fit.ImageGoalFitError, match=r"train-001\.npy: 1 cached goals, the home has 4; delete it"):
        fit.collect(goals, model, None, tmp_path, cache, progress=False)


def test_the_visual_path_is_a_checked_setting_and_needs_a_fitted_map(micro_tasks, tmp_path, text) -> None:
    cfg, data_dir = micro_tasks
    with pytest.raises(ConfigError, match=r"eval\.image_goals = 'pixels'; expected one of category, visual"):
        load_config("micro", ["eval.image_goals=pixels"])
    with pytest.raises(ConfigError, match=r"image_goal\.centre_fraction = 0\.0"):
        load_config("micro", ["image_goal.centre_fraction=0"])
    SceneEncoder(SMALL, text).save_pretrained(tmp_path / "run" / "encoder")
    visual = load_config("micro", ["eval.image_goals=visual"])
    env = make_env(dataclasses.replace(cfg.sim, renderer="embree"), data_dir, task=GOAT)
    with pytest.raises(AgentError, match=r"eval\.image_goals=visual: .* has no image-goal map .*train image-goals"):
        build_agent("3d-policy", env, visual, seed=0, checkpoint=str(tmp_path / "run"))
    _map().save_pretrained(image_goal_dir(tmp_path / "run" / "encoder"))
    built = build_agent("3d-policy", env, visual, seed=0, checkpoint=str(tmp_path / "run"))
    assert isinstance(built.agent.encoder, ImageGoalSceneEncoder) and built.extra["image_goals"] == "visual"
    plain = build_agent("3d-policy", env, cfg, seed=0, checkpoint=str(tmp_path / "run"))
    assert not isinstance(plain.agent.encoder, ImageGoalSceneEncoder) and "image_goals" not in plain.extra
    assert agent_label({"agent": "3d-policy", "extra": built.extra}).endswith("[image goals visual]")
    assert "image goals" not in agent_label({"agent": "3d-policy", "extra": plain.extra})
    # an agent without a scene encoder has no image path to take
    assert "image_goals" not in build_agent("nearest-frontier", env, visual, seed=0).extra
    assert json.loads(json.dumps(visual.to_dict()))["eval"]["image_goals"] == "visual"
