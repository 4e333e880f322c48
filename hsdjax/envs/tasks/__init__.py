"""The seven benchmark tasks of appendix A, for both robots: `hsdjax.envs.make(robot, task)`."""
