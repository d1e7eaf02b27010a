"""Scene families of the synthetic generator: who builds a sequence's scene and motion.

``classic`` is the original generator (``synth.random_scene`` / ``synth.random_trajectory``, the
demo's data); ``randomized`` (``randomized.py``) is the training family; the ``heldout-*`` families
(``heldout.py``) are built by their own layout, motion and texture code and are used only by
``python -m tes_export evaluate``, never for training or model selection.
"""

from __future__ import annotations

import zlib

import numpy as np

from .. import synth
from . import heldout, randomized

TRAINING = ("classic", "randomized")
HELDOUT = tuple(heldout.FAMILIES)
FAMILIES = TRAINING + HELDOUT
# A failed geometry check (a disparity at max_disp) redraws the sequence from the same stream.
ATTEMPTS = 20


def family_rng(family: str, seed: int, index: int) -> np.random.Generator:
    """``classic`` keeps the original stream (seed, index); other families mix in their name."""
    if family == "classic":
        return synth.sequence_rng(seed, index)
    tag = zlib.crc32(family.encode())
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, index, tag])))


def simulate(family: str, base: synth.SynthConfig, seed: int, index: int) -> synth.SynthSequence:
    """Sequence ``index`` of ``family`` for ``seed``; ``base`` gives the size, duration and windows."""
    if family not in FAMILIES:
        raise synth.SynthConfigError(f"unknown family {family!r}: expected one of {list(FAMILIES)}")
    if family == "classic":
        return synth.simulate(base, seed, index)
    base.validate()
    rng = family_rng(family, seed, index)
    build = randomized.build if family == "randomized" else heldout.FAMILIES[family]
    last = None
    for _ in range(ATTEMPTS):
        cfg, scene, traj = build(base, rng)
        try:
            return synth.simulate_scene(scene, traj, cfg, rng, seed, index)
        except synth.SynthGeometryError as e:
            last = e
    raise last
