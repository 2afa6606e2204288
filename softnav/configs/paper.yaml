# The paper's sizes: 360x640 sensors, Qwen2.5-VL-3B and DINOv3 ViT-B/16 from local paths, a
# 768-d scene encoder. Needs a GPU and the weights (see README "Paper preset"). It stands on its
# own (no `extends`), so nothing the CPU presets change for speed reaches the paper's recipe.
preset: paper
seed: 0
sim:
  width: 360
  height: 640
# the benchmark's size: the same homes and episodes as the tiny preset (one benchmark for both)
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
reproduce:
  # GOAT's and SG3D's rows on a scene encoder trained on each task's train split, as the paper
  # trains PQ3D for each benchmark (SoftNav's projector, LoRA and LM stay the OVON-trained ones)
  task_encoders: true
scene_encoder:
  embed_dim: 768
  episode_position: output  # tokens carry their episode-frame position, as PQ3D's (docs/deviations.md §13)
  num_layers: 4
  num_heads: 12
  point_hidden: 128
visual:
  backbone_path: null  # set to a local DINOv3 ViT-B/16 directory: --set visual.backbone_path=/path
  image_height: 320
  image_width: 192
  compression_channels: 512
  compression_blocks: 2
  lm_width: 2048
  memory_frames: 16  # the paper's K
projector:
  in_dim: 768
  out_dim: 2048
lm:
  preset: qwen2_5_vl_3b
  path: ""  # a local Qwen2.5-VL-3B-Instruct directory: --set lm.path=/path
  dtype: bfloat16
  hidden_size: 2048
prompt:
  placeholder_token: "<|vision_pad|>"
  delimiter_token: "<|im_end|>"
decision:
  constrained: false  # the 3B VLM writes coordinates unaided (tiny decodes under the grammar)
  # the paper's frontier decision (§III-D): the answer snaps to frontiers only; the scene encoder's
  # stop rule says when an object is the goal (the paper leaves it open: docs/deviations.md §4)
  encoder_stop: true
  snap_to_objects: false
