"""asolv: the A-SOLV encoder (a frozen ViT, invariant slot attention, an agglomerative slot
merger and the what/where head) and its baselines, computed in Rust, with NumPy in and out.

    >>> import numpy as np, asolv
    >>> encoder = asolv.Encoder()              # the embedded default, K = 4
    >>> frames = np.zeros((2, 240, 320, 3), np.uint8)
    >>> encoder.encode(frames).shape
    (2, 912)

See docs/python.md in the repository.
"""

from ._asolv import Encoder, __version__

__all__ = ["Encoder", "__version__"]
