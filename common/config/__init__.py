"""The one typed configuration: frozen dataclasses (``schema``), YAML presets and
overrides (``loading``).

Every field has a docstring (the string literal under it), which ``rfp train --help``
and the error for an unknown key show. Unknown keys fail and list the valid ones.
"""

from common.config.loading import (
    apply_overrides,
    flat_keys,
    help_text,
    load_config,
    preset_path,
    save_config,
    to_dict,
    with_overrides,
)
from common.config.schema import (
    BASELINES,
    CANDIDATES,
    KEYPOINT_CREDITS,
    REWARDS,
    WANDB_MODES,
    Config,
    ConfigError,
    DataConfig,
    EstimatorConfig,
    ModelConfig,
    SamplingConfig,
    TrainConfig,
    WandbConfig,
)
from common.flags import field_docs

__all__ = [
    "BASELINES",
    "CANDIDATES",
    "KEYPOINT_CREDITS",
    "REWARDS",
    "WANDB_MODES",
    "Config",
    "ConfigError",
    "DataConfig",
    "EstimatorConfig",
    "ModelConfig",
    "SamplingConfig",
    "TrainConfig",
    "WandbConfig",
    "apply_overrides",
    "field_docs",
    "flat_keys",
    "help_text",
    "load_config",
    "preset_path",
    "save_config",
    "to_dict",
    "with_overrides",
]
