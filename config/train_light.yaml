# Training recipe of the shipped light model (lc2_core/models/lc2-light/):
#   lc2 train --config config/train_light.yaml --data out/train_town_s1 --out lc2_core/models/lc2-light
# Keys not given here keep their defaults (see config/lc2.yaml, sections model and train).
model:
  variant: light
  input_height: 32
  input_width: 128
  clusters: 64
  pca_dim: 256
train:
  seed: 0
  threads: 1
  phase1_epochs: 8
  phase1_places: 16
  phase1_lr: 0.001
  phase2_epochs: 4
  phase2_batch: 16
  phase2_lr: 0.0001
  steps_per_epoch: 60
  negatives: 5
