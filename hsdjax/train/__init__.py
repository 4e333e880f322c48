"""Training: skill pre-training (`pretrain`), its presets, checkpoints and run logging.

`pretrain` here is the function; the module is `sys.modules["hsdjax.train.pretrain"]`
(`from hsdjax.train.pretrain import ...` works as usual).
"""

from hsdjax.train.pretrain import (
    PRESET_NAMES,
    SkillPretrainConfig,
    make_pretrain,
    preset,
    pretrain,
)

__all__ = ["PRESET_NAMES", "SkillPretrainConfig", "make_pretrain", "preset", "pretrain"]
