"""hsdjax: HSD-3 (Gehring et al., NeurIPS 2021) end to end in JAX and MuJoCo MJX."""

import contextlib as _contextlib
import io as _io

# MJX prints "Failed to import warp" on every start where the optional MuJoCo Warp backend is not
# installed; hsdjax uses MJX's JAX implementation only, so the notice is noise.
with _contextlib.redirect_stdout(_io.StringIO()):
    import mujoco.mjx  # noqa: F401

__version__ = "0.1.0"
