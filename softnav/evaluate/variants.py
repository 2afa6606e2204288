"""Every agent `softnav eval` knows, declared once: `VARIANTS`.

A variant says which builder makes it (`family`), what it reads from `--checkpoint`, and for the
SoftNav family its prompt interface, whether it is trained (SFT) or the zero-shot base LM, and
the token selector's K. `softnav agents`, evaluation (`evaluate.agents`), `softnav train sft`,
the reproduction (which variants it trains and which agents it evaluates, in this order) and the
report (its row labels) all read this list; adding a variant is one entry here
(`docs/architecture.md` §7).
"""

from __future__ import annotations

from dataclasses import dataclass

# families: which builder in `evaluate.agents` makes the agent
STEP = "step"  # picks every action itself (oracle, random)
FRONTIER = "frontier"  # frontier exploration with a recogniser
TEACHER = "teacher"  # the privileged geodesic teacher
ENCODER = "encoder"  # MTU3D's rule on the frozen scene encoder
SOFTNAV = "softnav"  # the LM policy (SoftNavAgent)


@dataclass(frozen=True)
class Variant:
    """One agent: its name, its builder, and what it needs."""

    name: str
    family: str
    label: str  # the report's row name
    interface: str | None = None  # SoftNav family: the prompt interface ("soft", "text-hint", "rich-text")
    trained: bool = False  # SoftNav family: SFT trains it (else the zero-shot base LM)
    selector_k: int | None = None  # the policy must hold a token selector keeping this many tokens
    reproduced: bool = False  # evaluated by `softnav reproduce`

    @property
    def needs_checkpoint(self) -> bool:
        return self.family in (ENCODER, SOFTNAV)


VARIANTS: tuple[Variant, ...] = (
    Variant("oracle", STEP, "Oracle (privileged)"),
    Variant("random", STEP, "Random"),
    Variant("random-frontier", FRONTIER, "Random frontier", reproduced=True),
    Variant("nearest-frontier", FRONTIER, "Nearest frontier", reproduced=True),
    # privileged: with eval.recogniser=encoder, the bound of any frontier chooser behind the encoder's stops
    Variant("best-frontier", FRONTIER, "Best frontier (privileged geodesic choice)"),
    Variant("teacher", TEACHER, "Teacher (privileged)"),
    Variant("teacher-closest", TEACHER, "Teacher, closest frontier (privileged)"),
    Variant("teacher-mixed", TEACHER, "Teacher, mixed (privileged)"),
    Variant("3d-policy", ENCODER, "3D policy (MTU3D's rule)", reproduced=True),
    Variant("text-hint", SOFTNAV, "Text-Hint", interface="text-hint", reproduced=True),
    Variant("softnav", SOFTNAV, "Soft tokens (SoftNav)", interface="soft", trained=True, reproduced=True),
    Variant("text-hint-lora", SOFTNAV, "Text-Hint + LoRA", interface="text-hint", trained=True, reproduced=True),
    Variant("rich-text", SOFTNAV, "Rich-Text (dist.+dir.+conf.)", interface="rich-text", reproduced=True),
    Variant("softnav-select-32", SOFTNAV, "SoftNav, top-32 tokens", interface="soft", trained=True, selector_k=32,
            reproduced=True),
    Variant("softnav-select-96", SOFTNAV, "SoftNav, top-96 tokens", interface="soft", trained=True, selector_k=96,
            reproduced=True),
    # not the paper's row (it runs Rich-Text zero-shot): Rich-Text trained with LoRA like Text-Hint + LoRA
    Variant("rich-text-lora", SOFTNAV, "Rich-Text + LoRA (not in the paper)", interface="rich-text", trained=True),
)  # fmt: skip
BY_NAME: dict[str, Variant] = {v.name: v for v in VARIANTS}
AGENTS: tuple[str, ...] = tuple(BY_NAME)


def variant(name: str) -> Variant:
    """The variant of that name; KeyError names the known ones."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown agent {name!r}: expected one of {', '.join(AGENTS)}") from None


def trained_variants() -> tuple[Variant, ...]:
    """The SoftNav variants SFT can train (`softnav train sft --agent`), in the list's order."""
    return tuple(v for v in VARIANTS if v.trained)


def reproduced_trained() -> tuple[Variant, ...]:
    """The trained variants the reproduction trains, in the order it trains them."""
    return tuple(v for v in trained_variants() if v.reproduced)


def reproduced_agents() -> tuple[str, ...]:
    """The agents the reproduction evaluates, in its order."""
    return tuple(v.name for v in VARIANTS if v.reproduced)
