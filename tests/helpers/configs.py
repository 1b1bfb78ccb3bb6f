"""Small training configurations the tests share."""

#: --set overrides of a training run that takes seconds: SuperPoint at 64x96,
#: 150 key points, PoseLib, in-process, no validation, a checkpoint every 2 steps.
FAST = [
    "model.backbone=superpoint",
    "data.image_height=64",
    "data.image_width=96",
    "data.synthetic_pairs=6",
    "data.synthetic_val_pairs=2",
    "sampling.num_keypoints=150",
    "estimator.name=poselib",
    "train.lr_features=1e-3",
    "train.checkpoint_every=2",
    "train.val_every=0",
    "train.workers=0",
    "train.batch_size=1",
]
