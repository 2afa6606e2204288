"""The agents `softnav eval --agent NAME` knows, built for one environment."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softnav.checkpoint_parts import ENCODER_DIR, POLICY_DIR
from softnav.config import ADDED_LATER, Config
from softnav.errors import SoftNavError
from softnav.evaluate.variants import AGENTS, ENCODER, FRONTIER, SOFTNAV, STEP, TEACHER, variant
from softnav.policy.baselines import FrontierAgent, RandomAgent
from softnav.teacher.privileged import GroundTruthRecogniser, OracleAgent, TeacherAgent

RECOGNISERS = ("ground-truth", "encoder")


class AgentError(SoftNavError, ValueError):
    """An unknown agent, or one asked for without what it needs."""


def reads_encoder_only(name: str) -> bool:
    """Whether the agent's checkpoint is read for its scene encoder alone (a `train encoder --out`
    directory or the encoder directory itself), rather than as a trained-agent directory."""
    return variant(name).family in (ENCODER, FRONTIER)


@dataclass
class BuiltAgent:
    agent: Any
    steps_itself: bool  # True: the agent picks every action; False: it uses the decision protocol
    extra: dict[str, Any] = field(default_factory=dict)  # copied into every result line's `extra`


def check_agent(name: str, checkpoint: str | None, cfg: Config | None = None) -> None:
    """Fail early, in the parent process, on what `build_agent` would fail on in every worker."""
    if name not in AGENTS:
        raise AgentError(f"unknown agent '{name}': expected one of {', '.join(AGENTS)}")
    if variant(name).needs_checkpoint and checkpoint is None:
        raise AgentError(f"agent '{name}' needs --checkpoint DIR (a directory written by `softnav train`)")
    if checkpoint is not None and not Path(checkpoint).is_dir():
        raise AgentError(f"--checkpoint {checkpoint}: no such directory")
    if cfg is not None:
        from softnav.mapping.segmenter import check_perception

        try:
            check_perception(cfg.perception)
        except ValueError as err:
            raise AgentError(str(err)) from None
    family = variant(name).family
    uses_encoder = family == ENCODER
    if cfg is not None and cfg.eval.scene_encoder:
        check_swapped_encoder(name, cfg.eval.scene_encoder)
    if cfg is not None and family in (ENCODER, FRONTIER):
        check_exhausted(cfg)
    if cfg is not None and family == FRONTIER:
        if cfg.eval.recogniser not in RECOGNISERS:
            raise AgentError(f"eval.recogniser '{cfg.eval.recogniser}': expected one of {', '.join(RECOGNISERS)}")
        uses_encoder = cfg.eval.recogniser == "encoder"
        if uses_encoder and checkpoint is None:
            raise AgentError("eval.recogniser=encoder needs --checkpoint DIR (written by `softnav train encoder`)")
        if not uses_encoder and checkpoint is not None:
            raise AgentError(
                f"--checkpoint {checkpoint}: agent '{name}' with eval.recogniser={cfg.eval.recogniser} reads no"
                " checkpoint (set eval.recogniser=encoder to use its encoder, or leave --checkpoint out)"
            )
    if checkpoint is not None and family in (STEP, TEACHER):
        raise AgentError(f"--checkpoint {checkpoint}: agent '{name}' reads no checkpoint; leave --checkpoint out")
    if checkpoint is not None and family == SOFTNAV:
        root = Path(checkpoint)
        if not (root / ENCODER_DIR).is_dir():
            raise AgentError(
                f"--checkpoint {checkpoint}: no encoder/ directory; agent '{name}' needs a checkpoint with encoder/"
                " and policy/ (written by `softnav train sft`, or a reproduction's checkpoints/<agent>/)"
            )
        from softnav.policy.agents import resolve_encoder_dir

        try:
            resolve_encoder_dir(root / ENCODER_DIR, "--checkpoint")
        except FileNotFoundError as err:
            raise AgentError(str(err)) from None
        if variant(name).trained and not (root / POLICY_DIR).is_dir():
            raise AgentError(
                f"--checkpoint {checkpoint}: no policy/ directory; agent '{name}' is trained"
                f" (`softnav train sft --agent {name} --out DIR`)"
            )
        from softnav.policy.policy import policy_base_lm, policy_directory

        policy_dir = policy_directory(root)
        if variant(name).trained and policy_dir is not None:
            policy_base_lm(policy_dir)  # its base LM is found from here, or a one-line error names it
    if uses_encoder and checkpoint is not None:
        from softnav.policy.agents import resolve_encoder_dir

        try:
            resolve_encoder_dir(checkpoint)
        except FileNotFoundError as err:
            raise AgentError(str(err)) from None


def check_swapped_encoder(name: str, scene_encoder: str) -> None:
    """`eval.scene_encoder` is read by the SoftNav family only, and must name an encoder."""
    if variant(name).family != SOFTNAV:
        raise AgentError(
            f"eval.scene_encoder {scene_encoder}: agent '{name}' reads no SoftNav checkpoint whose encoder it"
            " could replace (an encoder agent's encoder is its --checkpoint); leave eval.scene_encoder empty"
        )
    from softnav.policy.agents import resolve_encoder_dir

    try:
        resolve_encoder_dir(scene_encoder, "eval.scene_encoder")
    except FileNotFoundError as err:
        raise AgentError(str(err)) from None


def build_agent(name: str, env: Any, cfg: Config, seed: int, checkpoint: str | None = None) -> BuiltAgent:
    built = _build_agent(name, env, cfg, seed, checkpoint)
    if uses_scene_encoder(name, cfg):
        # the dtype its networks ran in, as resolved on this machine (runtime.precision=auto says
        # only what was asked); per line, since a run may be resumed on another machine
        dtype = getattr(built.agent, "dtype", None) or cfg.compute_dtype("cpu")
        built.extra = {**built.extra, "precision": str(dtype).removeprefix("torch.")}
        if cfg.eval.image_goals == "visual":  # its lines say so
            built.extra["image_goals"] = "visual"
    return built


def uses_scene_encoder(name: str, cfg: Config) -> bool:
    """Whether the agent reads a trained scene encoder (and so can read an image goal's image)."""
    family = variant(name).family
    return family in (ENCODER, SOFTNAV) or (family == FRONTIER and cfg.eval.recogniser == "encoder")


def _build_agent(name: str, env: Any, cfg: Config, seed: int, checkpoint: str | None = None) -> BuiltAgent:
    check_agent(name, checkpoint, cfg)
    family = variant(name).family
    if name == "oracle":
        return BuiltAgent(OracleAgent(env, goal_radius=cfg.sim.success_distance * 0.6), steps_itself=True)
    if name == "random":
        return BuiltAgent(RandomAgent(seed), steps_itself=True)
    if family == SOFTNAV:
        from softnav.evaluate.checkpoints import build_softnav_agent
        from softnav.policy.policy import ComponentError
        from softnav.policy.softnav_agent import AgentSetupError

        extra: dict[str, Any] = {}
        if cfg.decision.encoder_stop:  # the encoder recogniser's stop rule decides, the LM explores
            _, rule = _stop_rule(cfg)
            extra = {"recogniser": "encoder", **rule, "snap_to_objects": cfg.decision.snap_to_objects}
        if cfg.eval.scene_encoder:  # another encoder under the checkpoint's projector and LM: its lines say which
            extra["scene_encoder"] = cfg.eval.scene_encoder
        extra["tenths"] = cfg.decision.tenths  # how its answers chose the digit after each point
        extra["guardrail_ratio"] = cfg.decision.ratio  # the frontiers its answers may snap to
        try:
            return BuiltAgent(build_softnav_agent(name, cfg, str(checkpoint)), steps_itself=False, extra=extra)
        except (ComponentError, AgentSetupError) as err:
            raise AgentError(f"agent '{name}': {err}") from None
    if family == ENCODER:
        from softnav.policy.agents import three_d_policy

        _, extra = _stop_rule(cfg)
        weight = cfg.eval.frontier_distance_weight
        if not isinstance(weight, (int, float)) or not 0 <= weight < float("inf"):
            raise AgentError(f"eval.frontier_distance_weight {weight!r}: expected a number >= 0 (logit per metre)")
        encoder = _frozen_encoder(str(checkpoint), cfg)
        try:
            agent = three_d_policy(encoder, cfg.eval)
        except ValueError as err:
            raise AgentError(f"--checkpoint {checkpoint}: {err}") from None
        extra |= {"frontier_distance_weight": weight}
        return BuiltAgent(
            agent, steps_itself=False, extra={"recogniser": "encoder-heads", **extra, "checkpoint": str(checkpoint)}
        )
    if family == FRONTIER:
        recogniser, extra = _recogniser(cfg, checkpoint)
        choice = name.split("-")[0]
        geodesic = env.privileged_geodesic if choice == "best" else None
        eligible = None
        if cfg.eval.frontier_guardrail:
            from softnav.policy.decision import frontier_guardrail

            eligible = frontier_guardrail(cfg.decision.ratio, cfg.decision.ratio_floor)
            extra = {**extra, "frontier_guardrail": cfg.decision.ratio}
        agent = FrontierAgent(choice, recogniser, seed, geodesic, eligible)
        return BuiltAgent(agent, steps_itself=False, extra=extra)
    strategy = "best" if name == "teacher" else name.split("-")[1]
    return BuiltAgent(TeacherAgent(env, strategy=strategy, seed=seed), steps_itself=False)


def _frozen_encoder(checkpoint: str, cfg: Config) -> Any:
    """The trained scene encoder, frozen, in `runtime.precision`; one torch thread (each eval
    worker is one process). With `eval.image_goals=visual` it reads image goals from their image."""
    import torch

    from softnav.policy.agents import load_frozen_encoder
    from softnav.runtime import cast_frozen

    torch.set_num_threads(1)
    try:
        encoder = load_frozen_encoder(checkpoint)
    except (FileNotFoundError, ValueError) as err:
        raise AgentError(str(err)) from None
    cast_frozen(cfg.compute_dtype("cpu"), encoder)
    if cfg.eval.image_goals != "visual":
        return encoder
    from softnav.policy.agents import load_image_goal_map
    from softnav.policy.scene_encoding import ImageGoalSceneEncoder

    try:
        return ImageGoalSceneEncoder(encoder, load_image_goal_map(checkpoint))
    except (FileNotFoundError, ValueError) as err:
        raise AgentError(f"eval.image_goals=visual: {err}") from None


def _recogniser(cfg: Config, checkpoint: str | None) -> tuple[Any, dict[str, Any]]:
    """`eval.recogniser`: the privileged ground truth, or the encoder's grounding head (after `check_agent`)."""
    kind = cfg.eval.recogniser  # checked by check_agent
    if kind == "ground-truth":
        by_position = cfg.perception.segmenter == "geometric"
        return GroundTruthRecogniser(by_position=by_position), {"recogniser": kind}
    assert checkpoint is not None  # check_agent: eval.recogniser=encoder needs --checkpoint
    from softnav.policy.agents import EncoderRecogniser

    rule, extra = _stop_rule(cfg)
    try:
        recogniser = EncoderRecogniser(_frozen_encoder(checkpoint, cfg), rule)
    except ValueError as err:
        raise AgentError(f"--checkpoint {checkpoint}: {err}") from None
    return recogniser, {"recogniser": kind, **extra, "checkpoint": checkpoint}


def _stop_rule(cfg: Config) -> tuple[Any, dict[str, Any]]:
    """The encoder agents' shared `StopRule` from `eval.recogniser_threshold`, `eval.naming_threshold`
    and `eval.exhausted`."""
    from softnav.policy.agents import stop_rule

    check_exhausted(cfg)
    grounding, naming = cfg.eval.recogniser_threshold, cfg.eval.naming_threshold
    try:
        rule = stop_rule(cfg.eval)
    except ValueError as err:
        raise AgentError(f"eval.recogniser_threshold / eval.naming_threshold / eval.reserve_steps: {err}") from None
    extra = {"recogniser_threshold": grounding, "naming_threshold": naming, "exhausted": cfg.eval.exhausted}
    if cfg.eval.reserve_steps != ADDED_LATER["eval.reserve_steps"]:  # every line before the setting ran at that value
        extra["reserve_steps"] = cfg.eval.reserve_steps
    return rule, extra


def check_exhausted(cfg: Config) -> None:
    """`eval.exhausted` names one of the stop rule's choices for a home with nothing left to explore."""
    from softnav.policy.agents import EXHAUSTED

    if cfg.eval.exhausted not in EXHAUSTED:
        raise AgentError(f"eval.exhausted {cfg.eval.exhausted!r}: expected one of {', '.join(EXHAUSTED)}")
