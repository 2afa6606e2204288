# A few homes and a few episodes: the README demo and the end-to-end test (minutes on a CPU).
extends: tiny
preset: micro
dataset:
  homes: {train: 6, val_seen: 2, val_seen_synonyms: 2, val_unseen: 2}
  episodes_per_home: 6
eval:
  episodes_per_split: 6
