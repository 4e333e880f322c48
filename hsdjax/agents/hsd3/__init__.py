"""The HSD-3 high-level agent (Algorithm 2): networks and pure SAC updates for the factorized
action (F, g) of a goal space's index F and a goal g in that space (appendix D.1).

No environment and no training loop here: the loop builds ``HSD3Batch`` batches and calls
``HSD3.update``. SD and HSD-Bandit are data in the state (``allowed``, ``uniform``), not
compile-time switches. The derivation of the losses, the choices where the appendix and the
published code differ, and the variants are in ``docs/hsd3.md``.
"""

from hsdjax.agents.hsd3.agent import HSD3, init, make_hsd3
from hsdjax.agents.hsd3.config import (
    BATCH_KEYS,
    CRITIC_INPUTS,
    DISALLOWED_LOGIT,
    TASK_CHOICES,
    HSD3Batch,
    HSD3Config,
    HSD3State,
)
from hsdjax.agents.hsd3.losses import (
    actor_loss,
    alpha_c_loss,
    alpha_d_loss,
    as_batch,
    categorical_entropy,
    critic_target,
    masked_mean_log_prob,
    sample_subgoals,
    soft_value,
)
from hsdjax.agents.hsd3.networks import (
    SubgoalPolicy,
    SubsetGoalCritic,
    TaskPolicy,
    all_subsets_q,
    critic_action_input,
    plain_action_input,
)

__all__ = [
    "BATCH_KEYS",
    "CRITIC_INPUTS",
    "DISALLOWED_LOGIT",
    "HSD3",
    "HSD3Batch",
    "HSD3Config",
    "HSD3State",
    "SubgoalPolicy",
    "SubsetGoalCritic",
    "TASK_CHOICES",
    "TaskPolicy",
    "actor_loss",
    "all_subsets_q",
    "alpha_c_loss",
    "alpha_d_loss",
    "as_batch",
    "categorical_entropy",
    "critic_action_input",
    "critic_target",
    "init",
    "make_hsd3",
    "masked_mean_log_prob",
    "plain_action_input",
    "sample_subgoals",
    "soft_value",
]
