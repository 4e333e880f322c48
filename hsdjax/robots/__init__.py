"""Robot descriptions: MJCF, proprioception S^p, goal features S^g and the fall test."""

from hsdjax.robots.base import Robot
from hsdjax.robots.humanoid import HUMANOID
from hsdjax.robots.walker import WALKER

ROBOTS: dict[str, Robot] = {"walker": WALKER, "humanoid": HUMANOID}


def get_robot(name: str) -> Robot:
    if name not in ROBOTS:
        raise ValueError(f"unknown robot {name!r}; valid robots: {sorted(ROBOTS)}")
    return ROBOTS[name]


__all__ = ["ROBOTS", "Robot", "get_robot", "HUMANOID", "WALKER"]
