"""Shared fixtures: rendered synthetic sequences (cached for the session: rendering costs about
0.1 s per frame) and the shared real data beside the checkout."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@lru_cache(maxsize=None)
def _render(kind: str, n_frames: int, seed: int, items: tuple) -> object:
    from ddso.datasets.synthetic import render_sequence

    return render_sequence(kind=kind, n_frames=n_frames, seed=seed, **dict(items))


def rendered(kind: str, n_frames: int, seed: int, **kwargs: object):
    """A synthetic sequence, rendered once per test session."""
    return _render(kind, n_frames, seed, tuple(sorted(kwargs.items())))


def first_frames(seq, n: int):
    """The first ``n`` frames of a rendered sequence as a sequence of their own (ground truth
    included): tests in one file share one rendering instead of each rendering its own."""
    from ddso.datasets.synthetic import SyntheticSequence

    if not 0 < n <= len(seq):
        raise ValueError(f"need 1..{len(seq)} frames, got {n}")
    part = (lambda a: None if a is None else a[:n])
    return SyntheticSequence(seq.camera, seq.timestamps[:n], seq.poses[:n], seq.images[:n], depths=part(seq.depths),
                             exposures=seq.exposures[:n], irradiance=part(seq.irradiance), vignette=seq.vignette,
                             gamma=seq.gamma, name=f"{seq.name}-first{n}", metadata={**seq.metadata, "n_frames": n})


def shared_sequence(name: str) -> Path:
    """A folder of ../shared/data, or skip the test when it is absent."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"shared data {name} not found at {path}")
    return path
