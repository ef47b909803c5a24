"""asolv: the A-SOLV encoder (a frozen ViT, invariant slot attention, an agglomerative slot
merger and the what/where head) and its baselines, TOTO's pouring task as a Gymnasium
environment, and its datasets, computed in Rust, with NumPy in and out.

    >>> import numpy as np, asolv
    >>> encoder = asolv.Encoder()              # the embedded default, K = 4
    >>> frames = np.zeros((2, 240, 320, 3), np.uint8)
    >>> encoder.encode(frames).shape
    (2, 912)
    >>> import gymnasium as gym
    >>> env = gym.make("asolv/TotoPour-v0", image=True)

See docs/python.md in the repository.
"""


def _load_mujoco():
    """Loads MuJoCo's shared library from the ``mujoco`` wheel (a dependency, the same 3.17.0 the
    CLI installs) so that the native part, which links it, finds it."""
    import ctypes
    import glob
    import importlib.util
    import os

    spec = importlib.util.find_spec("mujoco")
    folders = list(spec.submodule_search_locations or []) if spec else []
    libraries = [p for folder in folders for p in sorted(glob.glob(os.path.join(folder, "libmujoco.so.*")))]
    if not libraries:
        raise ImportError("asolv needs MuJoCo 3.17.0's shared library from the mujoco wheel: pip install mujoco==3.17.0")
    ctypes.CDLL(libraries[0])


_load_mujoco()

from ._asolv import MUJOCO_VERSION, Encoder, __version__, matmul, set_matmul  # noqa: E402
from .dataset import Dataset  # noqa: E402
from .env import PourEnv, register  # noqa: E402

register()

__all__ = ["Dataset", "Encoder", "MUJOCO_VERSION", "PourEnv", "__version__", "matmul", "set_matmul"]
