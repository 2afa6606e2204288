# A few homes and a few episodes: the README demo and the end-to-end test (minutes on a CPU).
# Every stage of the tiny pipeline runs, with far less data and far fewer steps.
extends: tiny
preset: micro
dataset:
  homes: {train: 6, val_seen: 2, val_seen_synonyms: 2, val_unseen: 2}
  episodes_per_home: 6
  min_geodesic: 3.0
homes: {min_rooms: 4, max_rooms: 6}  # small homes: a demo in minutes
sim: {width: 90, height: 160, max_steps: 300}  # quarter-size sensors; small homes need fewer steps
prompt: {max_entities: 32}  # short text serialisations: the text variants train and decide in seconds
encoder_training:
  collect_episodes: 12
  zero_shot_episodes: 2
  epochs: 4
base_lm:
  steps: 20
  corpus: {arithmetic: 600, layouts: 1, questions_per_layout: 4}
sft:
  epochs: 1
  warmup_steps: 2
  save_every: 0
visual:
  memory_frames: 4
reproduce:
  sft_samples: 40
  sft_episodes_per_home: 0  # the benchmark's own episodes: the demo needs no more
  tasks: []  # the multi-goal transfer stays out of the demo (`softnav reproduce --preset tiny` runs it)
  # a micro encoder (12 teacher episodes) is too weak for its 3d-policy to succeed often (4 of 36
  # train episodes when measured), so the demo distils the privileged teacher instead
  sft_teacher: privileged
eval:
  # no frontier left and no object passes the stop rule (encoder recogniser, 3d-policy): go to the
  # object the rule scores best and stop there, not the paper's rescue (docs/deviations.md §17)
  exhausted: best-object
  episodes_per_split: 2
