# Training recipe of the shipped light model (lc2_core/models/lc2-light/), on a training
# town of another seed than the default benchmark (0) and the validation town (2), scanned
# by a dense LiDAR (OS1-128) whose rows the sensor augmentation subsamples into other
# sensors (train.sensor_variants; docs/generalisation.md):
#   lc2 sim --out out/train_town_128 --seed 3 --blocks 7 --length 2000 --sessions day1,day2,day3,night,night2 --lidar os1-128 --no-bags --no-png
#   lc2 train --config config/train_light.yaml --data out/train_town_128 --out out/lc2-light
# pooling 'gem' stops after phase 1 (GeM + psi-contrastive): in the runs we could afford on
# 2 shared cores, phase 2 (NetVLAD + triplets; pooling: netvlad) lowered the cross-modal
# recall. Phase 1 runs with a per-step cosine decay of the learning rate to 5 %
# (phase1_lr_final): the constant 1e-3 of the first recipe plateaued after 4 epochs and
# drifted; with the decay, more epochs helped up to 64 on the version-1 input. The
# version-2 model (camera-defined input frame, lc2_core/models/lc2-light-any/) runs this
# recipe's 48 epochs on one torch thread (on 2 shared cores two threads spun against each
# other), then two 24-epoch fine-tunes of itself at 3e-4, each with its own cosine decay:
#   lc2 train --finetune --model out/lc2-light-any-48 --config config/train_light.yaml --data out/train_town_128 --out out/lc2-light-any-72 --set train.phase1_epochs=24 --set train.phase1_lr=0.0003
#   (and again from -72 to -96; its config.json records every stage)
# Keys not given here keep their defaults (config/lc2.yaml, model and train).
model:
  variant: light
  input_height: 32
  input_width: 128
  pooling: gem
  clusters: 64
  pca_dim: 256
train:
  seed: 0
  threads: 1
  phase1_epochs: 48
  phase1_places: 16
  phase1_lr: 0.001
  phase1_lr_final: 0.05
  phase2_epochs: 4
  phase2_batch: 16
  phase2_lr: 0.0001
  steps_per_epoch: 60
  sensor_variants: 3
  negatives: 5
