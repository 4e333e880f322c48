"""Training: skill pre-training (`pretrain`), its presets, checkpoints and run logging; every
high-level method on the tasks (`train(make_config(...))`, `hsdjax.train.downstream`); playing
back a trained run or skill from its directory (`hsdjax.train.playback`).

`pretrain` here is the function; the module is `sys.modules["hsdjax.train.pretrain"]`
(`from hsdjax.train.pretrain import ...` works as usual).
"""

from hsdjax.train.downstream import make_config, train
from hsdjax.train.pretrain import (
    PRESET_NAMES,
    SkillPretrainConfig,
    make_pretrain,
    preset,
    pretrain,
)

__all__ = [
    "PRESET_NAMES",
    "SkillPretrainConfig",
    "make_config",
    "make_pretrain",
    "preset",
    "pretrain",
    "train",
]
