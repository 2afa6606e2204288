# The CPU preset: the whole pipeline on two cores, in hours (docs/architecture.md §5,
# docs/results-training-speed.md).
# Sensors are rendered at half the paper's resolution (same 42° hfov and portrait aspect),
# which quarters the ray-casting cost; docs/deviations.md says what that changes.
preset: tiny
seed: 0
sim:
  width: 180
  height: 320
dataset:
  homes: {train: 40, val_seen: 12, val_seen_synonyms: 12, val_unseen: 12}
  episodes_per_home: 12
mapping:
  size_cells: 640
eval:
  # no frontier left and no object passes the stop rule (encoder recogniser, 3d-policy): go to the
  # object the rule scores best and stop there, not the paper's rescue (docs/deviations.md §17)
  exhausted: best-object
  episodes_per_split: 120
  workers: 2
scene_encoder:
  embed_dim: 256
  # each token also carries its entity's episode-frame (x, y), the coordinate the LM writes; the
  # 3d-policy's heads are unchanged by it (docs/deviations.md §13, docs/results-soft-tokens.md)
  episode_position: output
visual:
  lm_width: 256
  # K = 4 frames (60 tokens) instead of the paper's 16 (240): at 16 the visual memory is 2/3 of a
  # soft prompt and sets the CPU cost of SFT and of every LM decision (docs/deviations.md)
  memory_frames: 4
projector:
  in_dim: 256
  out_dim: 256
lm:
  preset: tiny
  hidden_size: 256
# After SFT on 300 samples the tiny LM wrote no parseable coordinate on the held-out SFT samples
# (train homes; parse rate 0.0), so every LM decision fell back to the nearest frontier. Under the
# coordinate grammar the LM still chooses the numbers; the paper's 3B VLM needs no grammar.
decision:
  constrained: true
  # the paper's frontier decision (§III-D): the answer snaps to frontiers only, and the scene
  # encoder's stop rule (the 3d-policy's) says when an object is the goal. Chosen on the learning
  # study's held-out train homes: SR 37.5 against 4.2 when the LM's answer could stop at an object
  # (48 episodes, p < 0.0001; docs/results-learning-study.md, docs/deviations.md §4)
  encoder_stop: true
  snap_to_objects: false
# SFT at 5x the paper's projector rate (25x its LoRA rate) with a short warmup: the projector and
# LoRA start from random and zero on a 3M-parameter LM. At 4,800 samples a peak rate of 5e-4 learned
# the teacher's choice in three runs of three, 1e-3 in one of four. Six epochs (the paper's): on
# this preset's data they agreed with the teacher on 77 % of held-out decisions (0.60 m), two on
# 51 % (1.17 m, underfitting) (docs/results-learning-study.md, docs/deviations.md §14); the paper
# preset keeps the paper's recipe. Written as decimals: YAML reads 5e-4 as a string.
sft:
  projector_lr: 0.0005
  lora_lr: 0.0005
  warmup_steps: 20
# The SFT data: every decision of the teacher's successful episodes among 64 per train home (about
# 5,700 frontier decisions to train on, where the paper distils ~1,200): the tiny LM learns the choice
# at 4,800 samples and not at 1,200. The first 12 episodes per home are the benchmark's own; the
# rest come from a benchmark on the same homes generated beside it (`teacher.collect_sft.sft_benchmark`).
reproduce:
  sft_samples: 0
  sft_episodes_per_home: 64
# Full-rank LoRA on every projection of the tiny LM (rank 256 = its width): full fine-tuning of its
# linear layers. Rank 8 on four projections did not fit even the training decisions; this raised
# held-out agreement with the teacher from 2.8 % to 9.8 % (paired bootstrap p = 0.009) and cut the
# median error from 4.72 to 3.13 m (docs/results-learning-study.md, docs/deviations.md §14).
lora:
  r: 256
  alpha: 256
  target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
