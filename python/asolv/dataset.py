"""An ``asolv collect`` dataset folder from Python."""

from __future__ import annotations

import os

from . import _asolv


class Dataset:
    """The episodes of an ``asolv collect`` folder.

    ``len(dataset)`` episodes; ``dataset[i]`` is a dict of episode i's record (``seed``,
    ``noise``, ``initial_state``, ``final_reward``, ``success``, ``length``) and arrays:
    ``actions`` (T, 7), ``joints`` (T + 1, 7), ``rewards`` (T,) and ``states`` (T + 1, S) float64
    (MuJoCo's integration state before each action and after the last), and ``frames`` if the
    collection stored them. ``frames(i, steps)`` re-renders the camera images from the stored
    states; ``to_toto(path)`` writes TOTO's dataset pickle (``asolv export-toto``).
    """

    def __init__(self, path):
        self.path = os.fspath(path)
        self._native = _asolv.Dataset(self.path)

    def __len__(self):
        return len(self._native)

    def __getitem__(self, i):
        return self._native.episode_dict(self._index(i))

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    @property
    def info(self):
        """dataset.json: the collection's settings, MuJoCo version and episode records."""
        return self._native.info

    def frames(self, i, steps=None):
        """Episode i's camera frames before ``steps`` (default: every state, 0..T), exactly as
        they were seen: (len(steps), 240, 320, 3) uint8."""
        return self._native.render(self._index(i), None if steps is None else [int(t) for t in steps])

    def to_toto(self, path, images=False):
        """Writes TOTO's dataset pickle (a list of dicts of observations, actions, rewards,
        terminated and, with ``images``, the re-rendered frames); returns the episode count."""
        return self._native.to_toto(os.fspath(path), images)

    def _index(self, i):
        n = len(self)
        if not isinstance(i, int):
            raise TypeError(f"episode index must be an int, not {type(i).__name__}")
        if not -n <= i < n:
            raise IndexError(f"episode {i} of a dataset of {n} episodes")
        return i % n

    def __repr__(self):
        return f"Dataset({self.path!r}: {len(self)} episodes)"
