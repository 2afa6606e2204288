"""Where a checkpoint directory keeps its parts: one name per part, for every module that writes or
reads one.

A SoftNav-family checkpoint (`softnav train sft --out`, a reproduction's `checkpoints/<agent>/`, a
learning-study point) holds its frozen scene encoder in `ENCODER_DIR/`, a tiny preset's frozen base LM
in `BASE_LM_DIR/` (often links to the shared copies, `policy.link_parts`) and its trained projector and
LoRA in `POLICY_DIR/`. `softnav train encoder --out DIR` writes the encoder into `DIR/ENCODER_DIR/`, so an
encoder run's directory and a checkpoint's both hand `--encoder` the same part.
"""

from __future__ import annotations

ENCODER_DIR = "encoder"
BASE_LM_DIR = "base_lm"
POLICY_DIR = "policy"
