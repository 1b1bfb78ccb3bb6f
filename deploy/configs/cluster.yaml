# Cluster mode (ray job submit): the learner on the GPU head/worker, rollout actors
# on CPU nodes. Size `workers` from `rfp bench` (see deploy/README.md).
model:
  backbone: superpoint
  weights: /models/superpoint_v1.pth
data:
  source: yi
  path: /data/yi/st_peters_square/train
  vis_threshold: 100
  val_path: /data/yi/reichstag/test
  max_image_dim: 1024
train:
  iterations: 150000
  workers: 32
  batch_size: 8
  micro_batch_size: 2
  # The actors get the next step while the learner backpropagates this one; at
  # lr 1e-7 a gradient one update old is indistinguishable (README: Pipelining).
  max_staleness: 1
  device: cuda
  lr_features: 1.0e-7
  checkpoint_every: 1000
  val_every: 2000
wandb:
  mode: online
  # Read on the head by the driver when WANDB_API_KEY is not in its environment
  # (deploy/README.md: wandb credentials); never sent with the job.
  api_key_file: ~/.rfp/wandb_api_key
