"""Every named preset's learning rates and control cost, pinned: where appendix Tables 3 and 5 and
appendix E disagree with the published configs (always by exactly 10x), the presets take the
published value, and changing one should be a deliberate edit of this table."""

import pytest

from hsdjax.envs.pretrain import PretrainConfig
from hsdjax.train.flat_sac import preset as flat_sac_preset
from hsdjax.train.hsd3 import preset as hsd3_preset
from hsdjax.train.pretrain import preset as pretrain_preset

ROBOTS = ("walker", "humanoid")


def test_pretraining_control_cost_is_the_published_one():
    # Published: Walker 0.001, Humanoid 0 (Table 3: Walker 0.01).
    assert PretrainConfig.for_robot("walker").ctrl_cost == 0.001
    assert PretrainConfig.for_robot("humanoid").ctrl_cost == 0.0


@pytest.mark.parametrize("robot", ROBOTS)
@pytest.mark.parametrize(
    ("name", "lr"),
    [("paper", 1e-4), ("paper_parallel", 1e-4), ("smoke", 1e-4), ("fast", 1e-3)],
)
def test_pretraining_learning_rates(robot, name, lr):
    # Published 1e-4 for pi, Q, the temperature and the reachability Q (Table 3: 1e-3); `fast`
    # keeps 1e-3 for its 4-8x larger batches.
    c = pretrain_preset(robot, name)
    assert (c.actor_lr, c.critic_lr, c.alpha_lr, c.reach_lr) == (lr, lr, lr, lr)
    assert c.init_alpha == 0.1 and c.env_overrides in ((), (("horizon", 8),))


@pytest.mark.parametrize("name", ["paper", "parallel", "smoke"])
@pytest.mark.parametrize("method", ["hsd3", "sd", "hsd_bandit"])
def test_high_level_learning_rates(name, method):
    # Published: Walker pi_f 3e-4, pi_g 3e-4, Q 1e-4, temperatures 1e-4; the Humanoid's pi_f
    # 1e-4 (Table 5: lambda_f 3e-3 / 1e-3, lambda_g 3e-3, lambda_Q 1e-3, temperatures 1e-3).
    published = {"walker": (3e-4, 3e-4, 1e-4, 1e-4), "humanoid": (1e-4, 3e-4, 1e-4, 1e-4)}
    for robot in ROBOTS:
        c = hsd3_preset(name, robot=robot, method=method)
        assert (c.task_lr, c.subgoal_lr, c.critic_lr, c.alpha_lr) == published[robot]
        assert (c.init_alpha_c, c.init_alpha_d) == (1.0, 1.0)


@pytest.mark.parametrize("name", ["paper", "parallel", "smoke"])
def test_flat_sac_learning_rates(name):
    # Published walker_sac / humanoid_sac: 3e-4 for pi and Q, 1e-4 for the temperature, alpha0
    # 0.1 (appendix E: 0.003 for the networks).
    for robot in ROBOTS:
        c = flat_sac_preset(name, robot=robot)
        assert (c.actor_lr, c.critic_lr, c.alpha_lr, c.init_alpha) == (3e-4, 3e-4, 1e-4, 0.1)
