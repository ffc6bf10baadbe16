"""The simulator: seeded MakeHuman people, the PyBullet drone world, the gymnasium env.

Coordinates: metres, z up. A person stands with feet on z = 0 and faces +x (their left is +y).
Importing this package registers ``activeface/ActiveFace-v0`` (live) and
``activeface/ActiveFaceCached-v0`` (from a render cache) with gymnasium.
"""

import importlib.util

# Server-only and edge installs import activeface.sim.commands for the CLI, without gymnasium.
if importlib.util.find_spec("gymnasium") is not None:
    import gymnasium

    if "activeface/ActiveFace-v0" not in gymnasium.registry:
        gymnasium.register(
            "activeface/ActiveFace-v0", entry_point="activeface.sim.env:ActiveFaceEnv"
        )
        gymnasium.register(
            "activeface/ActiveFaceCached-v0",
            entry_point="activeface.sim.env:CachedActiveFaceEnv",
        )
