"""hsdjax: HSD-3 (Gehring et al., NeurIPS 2021) end to end in JAX and MuJoCo MJX."""

__version__ = "0.1.0"
