"""PQ3D-style 3D scene encoder with MTU3D's stage-2 heads (paper §III-B).

Entities are the agent's frontiers and fused objects (from `features.py`, egocentric frame).
Tokens: an object is a PointNet over its points (offsets from the box centre + RGB), max- and
mean-pooled, joined with its box (centre, size, distance); a frontier is its scalars (waypoint, distance,
extent, unknown area, centroid) joined with a small CNN over the occupancy crop around it. A
type embedding marks the kind. Each layer then runs (pre-norm, residual):

* spatial self-attention between entities, with a per-head bias computed by an MLP from each
  pair's relative (right, forward) offset and distance (with the egocentric frame the only
  positional signal; the encoder is equivariant to the order of the entity set);
* cross-attention to the instruction's MiniLM token states;
* a feed-forward block.

Episode-frame positions (`episode_position`, docs/deviations.md §13): the LM writes an entity's
episode-frame (x, y), so, as PQ3D's queries carry world-frame positions, an absolute positional
encoding of that coordinate (`EpisodePosition`) can be added to each entity: to the final query
(`output`: the heads read the query before it, and the position loss reaches only the encoding and
its head, so everything the 3d-policy uses is trained as without it) or to the token before the
layers (`input`: every head sees it). A linear position head regresses the coordinate from the
query, as PQ3D and MTU3D train their queries to predict boxes.

The output is one D-dim query per entity, frontiers first (`types.SceneTokens`). Heads:
grounding (per-object logit "this is the goal", plus a learned multiple of the cosine between
the object's open-vocabulary embedding and the instruction's sentence embedding), frontier
choice (per-frontier logit, softmax over frontiers), decision (object vs frontier, from a masked
mean/max pool of all queries, plus a learned multiple of the best grounding logit) and open
vocabulary (each object's query plus its own pre-context token mapped into MiniLM space; cosine
against category-name embeddings, contrastive), which is what lets an unseen "armchair" land
near "chair".
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from softnav._configbase import from_dict, to_dict
from softnav.encoders.config import EPISODE_POSITIONS, SceneEncoderConfig
from softnav.encoders.exemplars import NameExemplars
from softnav.encoders.features import (
    FRONTIER_DIM,
    OBJECT_BOX_DIM,
    POINT_DIM,
    SceneBatch,
    SceneFeatures,
    collate,
    scene_features,
)
from softnav.encoders.looks import NameLooks, object_looks
from softnav.encoders.text import TextEncoder, TextFeatures, shared_text_encoder
from softnav.geometry import EpisodeFrame, MapGrid
from softnav.types import FRONTIER, OBJECT, Frontier, Pose, SceneObject, SceneTokens

CONFIG_NAME = "scene_encoder_config.json"
WEIGHTS_NAME = "scene_encoder.safetensors"
CALIBRATION_NAME = "decision_calibration.json"  # written by training; absent: threshold 0
VOCABULARY_NAME = "vocabulary.json"  # the category names trained on; absent: no naming probabilities
RIVALS_NAME = "rival_names.json"  # names outside training that rival a novel goal's; absent: none
NOVEL_NAME_STOP_KEYS = ("novel_name_decision_threshold", "novel_name_grounding_threshold", "novel_name_naming_weight")
_NEG = -1e4  # finite "minus infinity" for masked logits (keeps softmax and max NaN-free)


@dataclass(frozen=True)
class NovelNameStop:
    """The stop rule for a goal name outside the training vocabulary (chosen on held-out train names
    by `train.stop_calibration`; `policy.agents.StopRule` applies it). A name the encoder never saw
    is grounded less confidently and less accurately than a trained one, so such a goal gets its own
    decision threshold and least goal probability, and its goal probability also reads the
    open-vocabulary head: sigmoid(grounding logit + `naming_weight` x log naming probability)."""

    decision_threshold: float
    min_grounding: float
    naming_weight: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return dict(zip(NOVEL_NAME_STOP_KEYS, (self.decision_threshold, self.min_grounding, self.naming_weight),
                        strict=True))  # fmt: skip


@dataclass
class SceneOutput:
    """Encoder outputs for a padded batch; masked entries of logits hold a large negative value."""

    queries: torch.Tensor  # (B, Nf + No, D), frontiers first
    frontier_mask: torch.Tensor  # (B, Nf)
    object_mask: torch.Tensor  # (B, No)
    frontier_logits: torch.Tensor  # (B, Nf)
    grounding_logits: torch.Tensor  # (B, No)
    decision_logits: torch.Tensor  # (B,) > 0 means "go to an object"
    object_text: torch.Tensor  # (B, No, text_dim), unit length
    positions: torch.Tensor | None = None  # (B, Nf + No, 2) episode-frame (x, y) metres (position head)
    object_looks: torch.Tensor | None = None  # (B, No, 7) fp32 measured looks, when the encoder names by them

    @property
    def n_frontier_slots(self) -> int:
        return int(self.frontier_mask.shape[1])

    def float(self) -> SceneOutput:
        """The outputs in fp32 (a bf16 encoder's, for readers that go on in numpy)."""
        return SceneOutput(*(t.float() if t is not None and t.is_floating_point() else t for t in
                             (getattr(self, f) for f in self.__dataclass_fields__)))  # fmt: skip


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, hidden), nn.GELU(), nn.Linear(hidden, out))


class ObjectTokenizer(nn.Module):
    """PointNet over points + box MLP -> one D-dim token per object."""

    def __init__(self, cfg: SceneEncoderConfig) -> None:
        super().__init__()
        h = cfg.point_hidden
        self.scale = cfg.position_scale
        self.point_mlp = nn.Sequential(nn.Linear(POINT_DIM, h), nn.GELU(), nn.Linear(h, 2 * h), nn.GELU())
        self.out = _mlp(4 * h + OBJECT_BOX_DIM, cfg.embed_dim, cfg.embed_dim)

    def forward(self, points: torch.Tensor, point_mask: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
        per_point = self.point_mlp(points)  # (B, No, P, 2h)
        weights = point_mask.unsqueeze(-1).to(per_point.dtype)
        # max pooling keeps extremes (shape); mean pooling keeps the typical colour, which max loses
        mean = (per_point * weights).sum(2) / weights.sum(2).clamp_min(1.0)
        peak = per_point.masked_fill(~point_mask.unsqueeze(-1), _NEG).max(dim=2).values
        peak = torch.where(point_mask.any(-1, keepdim=True), peak, torch.zeros_like(peak))
        box = torch.cat([box[..., :3] / self.scale, box[..., 3:6], box[..., 6:7] / self.scale], dim=-1)
        return self.out(torch.cat([peak, mean, box], dim=-1))


class FrontierTokenizer(nn.Module):
    """Scalar MLP + CNN over the occupancy crop -> one D-dim token per frontier."""

    def __init__(self, cfg: SceneEncoderConfig) -> None:
        super().__init__()
        h, c = cfg.crop_hidden, cfg.features.crop_channels
        self.scale = cfg.position_scale
        self.cnn = nn.Sequential(
            nn.Conv2d(c, h, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(h, 2 * h, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(2 * h, 2 * h, 3, stride=2, padding=1),
            nn.GELU(),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )
        self.out = _mlp(2 * h + FRONTIER_DIM, cfg.embed_dim, cfg.embed_dim)

    def forward(self, feats: torch.Tensor, crops: torch.Tensor) -> torch.Tensor:
        b, n = feats.shape[:2]
        crop_code = self.cnn(crops.flatten(0, 1)).view(b, n, -1)
        s = self.scale
        scalars = torch.cat(
            [feats[..., :4] / s, feats[..., 4:5] / s, torch.log1p(feats[..., 5:6].clamp_min(0)), feats[..., 6:9] / s],
            dim=-1,
        )
        return self.out(torch.cat([crop_code, scalars], dim=-1))


class EpisodePosition(nn.Module):
    """Episode-frame (x, y) in metres -> D: the coordinates over `position_scale` and sinusoids of
    wavelengths 1-32 m (room to home scale), through an MLP. Both are smooth in the position, so a
    coordinate seen in one home means the same in another."""

    WAVELENGTHS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)

    def __init__(self, cfg: SceneEncoderConfig) -> None:
        super().__init__()
        self.scale = cfg.position_scale
        self.register_buffer("freqs", 2 * math.pi / torch.tensor(self.WAVELENGTHS), persistent=False)
        self.mlp = _mlp(2 + 4 * len(self.WAVELENGTHS), cfg.embed_dim, cfg.embed_dim)

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        xy = xy.float()  # the angles in fp32 whatever the weights' dtype (a bf16 encoder's: runtime.cast_frozen)
        angles = (xy[..., None] * self.freqs.float()).flatten(-2)  # (..., 2K)
        features = torch.cat([xy / self.scale, torch.sin(angles), torch.cos(angles)], dim=-1)
        return self.mlp(features.to(self.mlp[0].weight.dtype))


class SpatialLayer(nn.Module):
    """Self-attention with pairwise-distance bias, cross-attention to text, feed-forward."""

    def __init__(self, cfg: SceneEncoderConfig) -> None:
        super().__init__()
        d, h = cfg.embed_dim, cfg.num_heads
        if d % h:
            raise ValueError(f"scene encoder embed_dim {d} is not divisible by num_heads {h}")
        self.heads, self.dropout = h, cfg.dropout
        self.norm1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d)
        self.text_norm = nn.LayerNorm(cfg.text_dim)
        self.cross = nn.MultiheadAttention(
            d, h, dropout=cfg.dropout, kdim=cfg.text_dim, vdim=cfg.text_dim, batch_first=True
        )
        self.norm3 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn_mult * d), nn.GELU(), nn.Linear(cfg.ffn_mult * d, d))

    def forward(
        self, x: torch.Tensor, attn_bias: torch.Tensor, text_states: torch.Tensor, text_mask: torch.Tensor
    ) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        drop = self.dropout if self.training else 0.0
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_bias, dropout_p=drop)
        x = x + self.proj(attn.transpose(1, 2).reshape(b, n, d))
        text = self.text_norm(text_states)
        x = x + self.cross(self.norm2(x), text, text, key_padding_mask=~text_mask, need_weights=False)[0]
        return x + self.ffn(self.norm3(x))


class SceneEncoder(nn.Module):
    """Frontiers + objects + instruction -> one query per entity, and the four stage-2 heads."""

    def __init__(self, cfg: SceneEncoderConfig | None = None, text_encoder: TextEncoder | None = None) -> None:
        super().__init__()
        self.cfg = cfg or SceneEncoderConfig()
        if self.cfg.episode_position not in EPISODE_POSITIONS:
            modes = ", ".join(EPISODE_POSITIONS)
            raise ValueError(f"scene_encoder.episode_position {self.cfg.episode_position!r}: expected one of {modes}")
        d = self.cfg.embed_dim
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.cfg.seed)
            self.objects = ObjectTokenizer(self.cfg)
            self.frontiers = FrontierTokenizer(self.cfg)
            self.type_embed = nn.Embedding(2, d)
            self.pair_bias = _mlp(3, 32, self.cfg.num_heads)
            self.layers = nn.ModuleList([SpatialLayer(self.cfg) for _ in range(self.cfg.num_layers)])
            self.norm = nn.LayerNorm(d)
            self.frontier_head = _mlp(d, d, 1)
            self.grounding_head = _mlp(d, d, 1)
            self.decision_head = _mlp(2 * d + 1, d, 1)
            self.open_vocab_head = _mlp(d, d, self.cfg.text_dim)
            self.open_vocab_skip = nn.Linear(d, d)
            self.ground_text_scale = nn.Parameter(torch.tensor(5.0))
            self.decision_ground_scale = nn.Parameter(torch.tensor(1.0))
            self.logit_scale = nn.Parameter(torch.tensor(math.log(1 / 0.07)))
            if self.episode_positions:  # created last, so egocentric encoders keep their initialisation
                self.episode_position = EpisodePosition(self.cfg)
                self.position_head = nn.Linear(d, 2)
        self._text_encoder = text_encoder
        # decision logits above this mean "go to an object"; calibrated on held-out train homes
        self.decision_threshold = 0.0
        # the category names the open-vocabulary head was trained against (set by training)
        self.vocabulary: list[str] = []
        # calibrated stacking: taken off every training name's open-vocabulary logit when a name is
        # ranked against them (chosen on held-out train names and homes; 0 = uncalibrated)
        self.seen_name_bias = 0.0
        # the stop rule for a goal name outside `vocabulary`, chosen on held-out train names
        # (train.stop_calibration); None: the trained names' rule for every name
        self.novel_name_stop: NovelNameStop | None = None
        # names ranked by predicted exemplars instead of the cosine (`encoders/exemplars.py`; fitted
        # after training on the training homes, chosen on held-out ones); None: by the cosine
        self.name_exemplars: NameExemplars | None = None
        # observed looks (colour, size) added to the name logits (`encoders/looks.py`; fitted after
        # training, their weight chosen on held-out homes); None: names read the embedding alone
        self.name_looks: NameLooks | None = None
        # names outside training that rival a novel goal's name in `naming_probs`: a background
        # vocabulary of household names the encoder never saw (set at calibration); empty: none
        self.rival_names: list[str] = []
        self._vocabulary_embeddings: tuple[tuple[str, ...], torch.Tensor] | None = None

    @property
    def episode_positions(self) -> bool:
        """True when tokens carry their entity's episode-frame position (`episode_position` not none)."""
        return self.cfg.episode_position != "none"

    def clip_groups(self) -> list[list[nn.Parameter]]:
        """Parameter groups whose gradients are clipped each on its own: with `episode_position:
        output` the positional encoding and its head apart, so they do not change the others' steps."""
        if self.cfg.episode_position != "output":
            return [list(self.parameters())]
        own = {id(p) for m in (self.episode_position, self.position_head) for p in m.parameters()}
        return [[p for p in self.parameters() if id(p) not in own], [p for p in self.parameters() if id(p) in own]]

    @property
    def text_encoder(self) -> TextEncoder:
        """MiniLM, loaded on first use (frozen, not part of this module's weights; one per process)."""
        if self._text_encoder is None:
            self._text_encoder = shared_text_encoder(self.cfg.text)
        return self._text_encoder

    def _attn_bias(self, pos: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, H, N, N) additive bias: pairwise-offset MLP, masked keys off (a token always sees itself)."""
        rel = (pos[:, None, :, :] - pos[:, :, None, :]) / self.cfg.position_scale  # (B, N, N, 2)
        dist = rel.norm(dim=-1, keepdim=True)
        bias = self.pair_bias(torch.cat([rel, dist], dim=-1)).permute(0, 3, 1, 2)
        n = pos.shape[1]
        allowed = mask[:, None, None, :] | torch.eye(n, dtype=torch.bool, device=pos.device)[None, None]
        return bias.masked_fill(~allowed, float("-inf"))

    def forward(self, batch: SceneBatch, text: TextFeatures) -> SceneOutput:
        if text.states.shape[0] != batch.object_box.shape[0]:
            raise ValueError(f"text batch {text.states.shape[0]} != scene batch {batch.object_box.shape[0]}")
        fr = self.frontiers(batch.frontier_feats, batch.frontier_crops) + self.type_embed.weight[FRONTIER]
        ob = self.objects(batch.object_points, batch.object_point_mask, batch.object_box)
        ob = ob + self.type_embed.weight[OBJECT]
        x = torch.cat([fr, ob], dim=1)
        mask = torch.cat([batch.frontier_mask, batch.object_mask], dim=1)
        if self.episode_positions:
            xy = torch.cat([batch.frontier_episode_xy, batch.object_episode_xy], dim=1)
            if torch.isnan(xy[mask]).any():
                raise ValueError(
                    "this scene encoder reads episode-frame positions (episode_position) but the features"
                    " carry no episode frame; pass the frame to scene_features (decision lists collected before"
                    " it was recorded: fill it in with decision_lists.with_episode_frames)"
                )
            xy = torch.nan_to_num(xy)
            if self.cfg.episode_position == "input":
                x = x + self.episode_position(xy)
        pos = torch.cat([batch.frontier_feats[..., [0, 2]], batch.object_box[..., [0, 2]]], dim=1)
        bias = self._attn_bias(pos, mask)
        for layer in self.layers:
            x = layer(x, bias, text.states, text.mask)
        x = self.norm(x)
        nf = fr.shape[1]
        q_fr, q_ob = x[:, :nf], x[:, nf:]

        # what an object is depends on the object alone: the open-vocabulary embedding reads its own
        # token as well as its contextual query, so recognition is not diluted by its neighbours
        object_text = F.normalize(self.open_vocab_head(q_ob + self.open_vocab_skip(ob)), dim=-1)
        text_sim = (object_text * text.pooled[:, None, :]).sum(-1)
        grounding = self.grounding_head(q_ob).squeeze(-1) + self.ground_text_scale * text_sim
        grounding = grounding.masked_fill(~batch.object_mask, _NEG)
        frontier = self.frontier_head(q_fr).squeeze(-1).masked_fill(~batch.frontier_mask, _NEG)

        weights = mask.unsqueeze(-1).to(x.dtype)
        mean = (x * weights).sum(1) / weights.sum(1).clamp_min(1.0)
        peak = x.masked_fill(~mask.unsqueeze(-1), _NEG).max(1).values
        best_ground = grounding.max(1, keepdim=True).values.clamp_min(-20.0)
        decision = self.decision_head(torch.cat([mean, peak, best_ground], dim=-1)).squeeze(-1)
        decision = decision + self.decision_ground_scale * best_ground.squeeze(-1)  # "the goal is in view"
        queries, positions = x, None
        if self.cfg.episode_position == "output":
            code = self.episode_position(xy)
            queries = x + code
            positions = self.position_head(x.detach() + code) * self.cfg.position_scale
        elif self.cfg.episode_position == "input":
            positions = self.position_head(x) * self.cfg.position_scale
        looks = None
        if self.name_looks is not None:
            looks = object_looks(batch.object_points, batch.object_point_mask, batch.object_box)
        return SceneOutput(
            queries,
            batch.frontier_mask,
            batch.object_mask,
            frontier,
            grounding,
            decision,
            object_text,
            positions,
            looks,
        )

    def open_vocab_logits(self, output: SceneOutput, name_embeddings: torch.Tensor) -> torch.Tensor:
        """(B, No, V) scaled cosines between each object and each category-name embedding."""
        names = F.normalize(name_embeddings, dim=-1)
        return self.logit_scale.exp().clamp(max=100.0) * output.object_text @ names.T

    def name_logits(self, output: SceneOutput, names: list[str], name_embeddings: torch.Tensor) -> torch.Tensor:
        """(B, No, V) how well each object fits each name, as this encoder ranks names: by the
        predicted exemplars where it has them, else by `open_vocab_logits` (what training optimises);
        plus the observed looks' log-likelihood where it has name looks. `names` label the
        embeddings' rows ("" for an embedding without a name, an image goal's)."""
        exemplars = self.name_exemplars
        if exemplars is None:
            logits = self.open_vocab_logits(output, name_embeddings)
        else:
            logits = exemplars.logits(output.object_text, exemplars.exemplars(names, name_embeddings))
        if self.name_looks is None:
            return logits
        if output.object_looks is None:
            raise ValueError("this encoder names by observed looks but the output carries none (run the encoder with"
                             " its name_looks set)")  # fmt: skip
        looks = self.name_looks.log_likelihoods(output.object_looks, names, name_embeddings)
        return (logits.double() + self.name_looks.weight * looks).to(logits.dtype)

    @torch.no_grad()
    def naming_probs(self, output: SceneOutput, name: str, embedding: torch.Tensor | None = None) -> torch.Tensor:
        """(B, No) probability that each object is a `name`, by the open-vocabulary head's softmax over
        the training vocabulary, the rival names and `name`: a new name must win against every name it
        was trained on, whose logits carry the calibrated `seen_name_bias` less, and against the rival
        names (names outside training that are not the goal's, on equal terms). `embedding` (its
        pooled text embedding) stands for a goal that has no name, an image goal's: it is never a
        training name."""
        if not self.vocabulary:
            raise ValueError("this encoder has no training vocabulary (vocabulary.json): it cannot name objects")
        key, rivals = tuple(self.vocabulary), tuple(n for n in self.rival_names if n not in self.vocabulary)
        if self._vocabulary_embeddings is None or self._vocabulary_embeddings[0] != key + rivals:
            self._vocabulary_embeddings = (key + rivals, self.text_encoder.encode(list(key + rivals)))
        embeddings, names = self._vocabulary_embeddings[1], list(key + rivals)
        if name in rivals:  # the goal's own name is no rival of itself
            keep = [i for i, n in enumerate(names) if i < len(key) or n != name]
            embeddings, names = embeddings[keep], [names[i] for i in keep]
        index = len(names)  # the goal's entry: a new one unless it is a training name
        if embedding is not None:
            embeddings = torch.cat([embeddings, embedding.reshape(1, -1).to(embeddings.dtype)])
            names.append("")
        elif name in key:
            index = key.index(name)
        else:
            embeddings = torch.cat([embeddings, self.text_encoder.encode([name])])
            names.append(name)
        device = output.object_text.device
        logits = self.name_logits(output, names, embeddings.to(device))
        seen = torch.zeros(embeddings.shape[0], device=device, dtype=logits.dtype)
        seen[: len(key)] = self.seen_name_bias
        probs = torch.softmax(logits - seen, dim=-1)
        return probs[..., index]

    def text_features(self, instructions: list[str]) -> TextFeatures:
        first = next(self.parameters())
        return self.text_encoder.encode_features(instructions).to(first.device, first.dtype)

    @torch.no_grad()
    def encode_features(
        self, features: SceneFeatures, instruction: str, text: TextFeatures | None = None
    ) -> tuple[SceneTokens, SceneOutput]:
        """One decision's stored features -> `SceneTokens` (frontiers first) and the raw heads, in
        one forward over all its entities. Runs in the weights' dtype (`runtime.cast_frozen`);
        everything comes back in fp32. `text` replaces the instruction's MiniLM features (an image
        goal's, `encoders/image_goal.py`)."""
        first = next(self.parameters())
        goal = self.text_features([instruction]) if text is None else text.to(first.device, first.dtype)
        out = self(collate([features]).to(first.device, first.dtype), goal).float()
        nf, no = features.n_frontiers, features.n_objects
        slots = out.n_frontier_slots
        queries = torch.cat([out.queries[0, :nf], out.queries[0, slots : slots + no]], dim=0).cpu()
        fr_scores = torch.softmax(out.frontier_logits[0, :nf], dim=0) if nf else torch.zeros(0)
        ob_scores = torch.sigmoid(out.grounding_logits[0, :no])
        tokens = SceneTokens(
            embeddings=queries,
            kinds=np.array([FRONTIER] * nf + [OBJECT] * no, dtype=np.int64),
            positions=np.concatenate([features.frontier_positions, features.object_positions]).reshape(-1, 3),
            entity_ids=np.concatenate([features.frontier_ids, features.object_ids]).astype(np.int64),
            scores=torch.cat([fr_scores.cpu(), ob_scores.cpu()]).numpy().astype(np.float64),
        )
        return tokens, out

    def encode(
        self,
        frontiers: list[Frontier],
        objects: list[SceneObject],
        maps: np.ndarray,
        grid: MapGrid,
        pose: Pose,
        instruction: str,
        frame: EpisodeFrame | None = None,
    ) -> SceneTokens:
        """The agent's view of the scene -> one query per entity (what the projector reads); `frame`
        (the episode frame) is required by an encoder with an `episode_position`."""
        feats = scene_features(frontiers, objects, maps, grid, pose, self.cfg.features, frame)
        return self.encode_features(feats, instruction)[0]

    def save_pretrained(self, directory: str | Path) -> None:
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        (out / CONFIG_NAME).write_text(json.dumps(to_dict(self.cfg), indent=2))
        save_file({k: v.contiguous() for k, v in self.state_dict().items()}, str(out / WEIGHTS_NAME))
        calibration = {"decision_threshold": self.decision_threshold, "seen_name_bias": self.seen_name_bias}
        if self.novel_name_stop is not None:
            calibration |= self.novel_name_stop.as_dict()
        (out / CALIBRATION_NAME).write_text(json.dumps(calibration, indent=2))
        if self.vocabulary:
            (out / VOCABULARY_NAME).write_text(json.dumps(sorted(self.vocabulary), indent=0))
        if self.name_exemplars is not None:
            self.name_exemplars.save(out)
        if self.name_looks is not None:
            self.name_looks.save(out)
        if self.rival_names:
            (out / RIVALS_NAME).write_text(json.dumps(sorted(self.rival_names), indent=0))

    @classmethod
    def from_pretrained(cls, directory: str | Path, text_encoder: TextEncoder | None = None) -> SceneEncoder:
        path = Path(directory)
        for name in (CONFIG_NAME, WEIGHTS_NAME):
            if not (path / name).is_file():
                raise FileNotFoundError(f"scene encoder checkpoint {str(path)!r} lacks {name}")
        data = json.loads((path / CONFIG_NAME).read_text())
        data.setdefault("episode_position", "none")  # checkpoints saved before the option existed
        cfg = from_dict(SceneEncoderConfig, data, "scene_encoder_config")
        model = cls(cfg, text_encoder)
        missing, unexpected = model.load_state_dict(load_file(str(path / WEIGHTS_NAME)), strict=False)
        if missing or unexpected:
            raise ValueError(f"scene encoder checkpoint {str(path)!r}: missing {missing}, unexpected {unexpected}")
        if (path / CALIBRATION_NAME).is_file():
            calibration = json.loads((path / CALIBRATION_NAME).read_text())
            for key in ("decision_threshold", "seen_name_bias"):  # the bias is absent from older encoders
                value = calibration.get(key, 0.0 if key == "seen_name_bias" else None)
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ValueError(f"{path / CALIBRATION_NAME}: {key} {value!r} is not a finite number")
                setattr(model, key, float(value))
            model.novel_name_stop = _novel_name_stop(calibration, path / CALIBRATION_NAME)
        if (path / VOCABULARY_NAME).is_file():
            names = json.loads((path / VOCABULARY_NAME).read_text())
            if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
                raise ValueError(f"{path / VOCABULARY_NAME}: expected a JSON list of category names")
            model.vocabulary = names
        if (path / RIVALS_NAME).is_file():
            rivals = json.loads((path / RIVALS_NAME).read_text())
            if not isinstance(rivals, list) or not all(isinstance(n, str) and n for n in rivals):
                raise ValueError(f"{path / RIVALS_NAME}: expected a JSON list of category names")
            model.rival_names = rivals
        model.name_exemplars = NameExemplars.load(path)
        model.name_looks = NameLooks.load(path)
        return model.eval()


def _novel_name_stop(calibration: dict, path: Path) -> NovelNameStop | None:
    """The calibration's stop rule for names outside the training vocabulary (absent: None)."""
    present = [key for key in NOVEL_NAME_STOP_KEYS if key in calibration]
    if not present:
        return None
    values = [calibration.get(key) for key in NOVEL_NAME_STOP_KEYS]
    if len(present) != len(NOVEL_NAME_STOP_KEYS) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values
    ):
        raise ValueError(f"{path}: expected {', '.join(NOVEL_NAME_STOP_KEYS)} as finite numbers, got {values}")
    decision, grounding, weight = (float(v) for v in values)
    if not 0.0 <= grounding <= 1.0 or weight < 0:
        raise ValueError(f"{path}: novel_name_grounding_threshold {grounding} must be a probability and"
                         f" novel_name_naming_weight {weight} at least 0")  # fmt: skip
    return NovelNameStop(decision, grounding, weight)
