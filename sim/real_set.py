"""The real set of ``activeface bench gallery``: simulated people rendered at varied poses and
lights, embedded by the service's recognizer (the recipe, its cache and the synthetic identities
made from it: :mod:`activeface.server.bench.gallery_data`).

Here rather than beside the benchmark because rendering is the simulator's and the server
imports no simulator (docs/architecture.md): the command hands :func:`render_real_set` to the
benchmark, which calls it only when the cache lacks the set. The simulator's modules are
imported when it renders, so a cached set runs on a server-only install, as it always did.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from activeface.server.bench.gallery_data import RealSet, RealSetRecipe


def render_real_set(recipe: RealSetRecipe) -> RealSet:
    """Render and embed the views of ``recipe`` (about 0.5-1 s per view on 2 cores; the people
    are built first when missing, see ``activeface humans build``). Views where no face is found
    are left out; a person keeps at least two views or is dropped."""
    from activeface.people import ensure_people
    from activeface.reporting import progress_console, track
    from activeface.sim.person_scene import PersonScene, random_light
    from activeface.sim.reward import simulated_recognizer

    dirs = ensure_people(recipe.people_seed, recipe.people)
    recognizer = simulated_recognizer()
    rng = np.random.default_rng(np.random.SeedSequence([recipe.view_seed, 0x6A11]))
    rows: list[NDArray[np.float32]] = []
    person: list[int] = []
    views = [(p, d) for p, d in enumerate(dirs) for _ in range(recipe.views)]
    with PersonScene() as scene:
        loaded = -1
        for p, directory in track(
            views, description="rendering and embedding people", console=progress_console()
        ):
            if p != loaded:
                scene.load_person(directory)
                loaded = p
            distance_m = float(rng.uniform(recipe.min_distance_m, recipe.max_distance_m))
            yaw_deg = float(rng.uniform(-recipe.max_yaw_deg, recipe.max_yaw_deg))
            faces = recognizer.run(scene.render(distance_m, yaw_deg, random_light(rng))).faces
            if faces and faces[0].embedding is not None:
                rows.append(faces[0].embedding)
                person.append(p)
    labels = np.array(person, dtype=np.int64)
    kept = [p for p in np.unique(labels) if np.count_nonzero(labels == p) >= 2]
    if len(kept) < 2:
        raise RuntimeError("fewer than two people with two detected views: no real set")
    mask = np.isin(labels, kept)
    renumbered = np.searchsorted(np.array(kept), labels[mask])
    return RealSet(np.stack(rows)[mask].astype(np.float32), renumbered.astype(np.int64))
