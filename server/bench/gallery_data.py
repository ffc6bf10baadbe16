"""Embeddings of real structure for the gallery's index benchmark and its recall figure.

The real set: the recognizer's embeddings of simulated people rendered at varied poses and
lights (:func:`real_embeddings`, cached under the cache dir by a digest of its recipe). The
rendering is the simulator's (:func:`activeface.sim.real_set.render_real_set`), handed in by the
command: the server imports no simulator (docs/architecture.md), so a cached set needs none. The
synthetic identities (:func:`synthetic_identities`): many identities made from the real set, so a
gallery of a million spreads like real people do, not like isotropic noise:

- a real person ``p`` is drawn at random; its mean embedding ``m_p`` over its views;
- the identity's centre ``c = m_p + o`` with ``o ~ N(0, S)``: ``S`` is the covariance of all the
  real embeddings (so the offsets follow the directions real faces vary along: 90% of that
  variance lies in ~25 of the 128 dimensions, not spread evenly as isotropic noise would be),
  scaled so its trace is the real people's means' (``128 s^2``, ``s`` the between-person
  spread: the RMS over dimensions of the per-dimension std of the means); two identities of one
  real person then lie about as far apart as two real people;
- its enrolled embedding ``c + (v_a - m_p)`` and its query ``c + (v_b - m_p)``: two different real
  views ``a != b`` of ``p``, so a query lies from its identity as a real genuine pair does.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

RECIPE_VERSION = 1  # of the real set: bump when the rendering or the cache layout changes


@dataclass(frozen=True)
class RealSetRecipe:
    """How the real set is made: ``people`` simulated people of ``people_seed``, ``views`` renders
    each at a distance U[``min_distance_m``, ``max_distance_m``], a camera yaw
    U[-``max_yaw_deg``, ``max_yaw_deg``] around the person and a random light (``view_seed``)."""

    people_seed: int = 1
    people: int = 12
    views: int = 20
    min_distance_m: float = 1.0
    max_distance_m: float = 2.0
    max_yaw_deg: float = 40.0
    view_seed: int = 0

    def digest(self, model_id: str) -> str:
        """16 hex digits naming the recipe (and the embedding model) in the cache."""
        text = json.dumps(
            {**asdict(self), "model_id": model_id, "version": RECIPE_VERSION}, sort_keys=True
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RealSet:
    """Embeddings (n, 128) float32 and the person index (n,) int64 of each."""

    embeddings: NDArray[np.float32]
    person: NDArray[np.int64]

    def means(self) -> NDArray[np.float32]:
        """Each person's mean embedding, shape (people, 128)."""
        people = int(self.person.max()) + 1
        return np.stack([self.embeddings[self.person == p].mean(axis=0) for p in range(people)])


def real_set_path(cache_dir: Path, recipe: RealSetRecipe, model_id: str) -> Path:
    return cache_dir / "bench" / "gallery" / f"real-{recipe.digest(model_id)}.npz"


RenderRealSet = Callable[[RealSetRecipe], RealSet]
"""Renders and embeds the real set of a recipe (the simulator's, see the module docstring)."""


def real_embeddings(
    cache_dir: Path, render: RenderRealSet, recipe: RealSetRecipe | None = None
) -> RealSet:
    """The real set of ``recipe``, from the cache or made now by ``render`` (minutes) and cached:
    written under a temporary name and renamed, so a crash leaves no half file."""
    from activeface.server.recognizer import DLIB_RESNET_MODEL_ID

    recipe = recipe or RealSetRecipe()
    path = real_set_path(cache_dir, recipe, DLIB_RESNET_MODEL_ID)
    if path.is_file():
        with np.load(path) as data:
            return RealSet(data["embeddings"].astype(np.float32), data["person"].astype(np.int64))
    real = render(recipe)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial.npz")
    np.savez(partial, embeddings=real.embeddings, person=real.person)
    partial.rename(path)
    return real


@dataclass(frozen=True)
class SyntheticIdentities:
    """``enrolled`` (n, 128): one embedding per identity; ``queries`` (n, 128): a second view of
    each identity (row i is a query of identity i); ``spread`` the between-person spread ``s``."""

    enrolled: NDArray[np.float32]
    queries: NDArray[np.float32]
    spread: float


def between_person_spread(real: RealSet) -> float:
    """``s``: the RMS over dimensions of the per-dimension std of the people's means."""
    return float(np.sqrt(np.mean(np.var(real.means(), axis=0))))


def offset_factor(real: RealSet) -> NDArray[np.float32]:
    """``F`` (128, 128) with ``F F^T = S`` (see the module docstring): offsets are ``z F^T``,
    ``z ~ N(0, I)``."""
    covariance = np.cov(real.embeddings.astype(np.float64), rowvar=False)
    scale = real.embeddings.shape[1] * between_person_spread(real) ** 2 / np.trace(covariance)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance * scale)
    factor: NDArray[np.float32] = (eigenvectors * np.sqrt(np.clip(eigenvalues, 0.0, None))).astype(
        np.float32
    )
    return factor


def synthetic_identities(real: RealSet, count: int, seed: int = 0) -> SyntheticIdentities:
    """``count`` identities made from ``real`` (see the module docstring for the recipe)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E7]))
    means = real.means()
    deviations = real.embeddings - means[real.person]
    spread = between_person_spread(real)
    factor = offset_factor(real)
    by_person = [np.flatnonzero(real.person == p) for p in range(len(means))]
    enrolled = np.empty((count, real.embeddings.shape[1]), dtype=np.float32)
    queries = np.empty_like(enrolled)
    chunk = 65_536  # bounded temporaries at a million identities
    for start in range(0, count, chunk):
        n = min(chunk, count - start)
        people = rng.integers(0, len(means), n)
        offsets = rng.standard_normal((n, means.shape[1]), dtype=np.float32) @ factor.T
        centres = means[people] + offsets
        first = np.empty(n, dtype=np.int64)
        second = np.empty(n, dtype=np.int64)
        for p, views in enumerate(by_person):
            chosen = np.flatnonzero(people == p)
            a = rng.integers(0, len(views), len(chosen))
            b = (a + rng.integers(1, len(views), len(chosen))) % len(views)  # b != a
            first[chosen], second[chosen] = views[a], views[b]
        enrolled[start : start + n] = centres + deviations[first]
        queries[start : start + n] = centres + deviations[second]
    return SyntheticIdentities(enrolled, queries, spread)
