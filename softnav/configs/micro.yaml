# A few homes and a few episodes: the README demo and the end-to-end test (minutes on a CPU).
# Every stage of the tiny pipeline runs, with far less data and far fewer steps.
extends: tiny
preset: micro
dataset:
  homes: {train: 6, val_seen: 2, val_seen_synonyms: 2, val_unseen: 2}
  episodes_per_home: 6
  min_geodesic: 3.0
homes: {min_rooms: 4, max_rooms: 6}  # small homes: a demo in minutes
encoder_training:
  collect_episodes: 12
  zero_shot_episodes: 6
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
eval:
  episodes_per_split: 2
