"""Learning agents (pure-function SAC and the HSD-3 high level built from its pieces)."""
