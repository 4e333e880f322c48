"""MuJoCo MJX for every hsdjax module, imported without its start-up notice.

MJX prints "Failed to import warp" wherever the optional MuJoCo Warp backend is not installed;
hsdjax uses MJX's JAX implementation only, so the notice is noise. The import lives here, not in
`hsdjax/__init__.py`, so that `import hsdjax` and `hsdjax --help` do not pay for JAX and MJX.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx
    from mujoco.mjx._src import support

__all__ = ["mjx", "support"]
