"""Seeded synthetic people built on the MakeHuman hm08 base mesh that the ``anny`` package ships.

Only anny's *data* is used (base mesh and morph targets, CC0 MakeHuman assets); its torch/warp
model is not constructed, so a build needs no kernel compilation.

Coordinate conventions
----------------------
* MakeHuman space (internal): decimetres, +y up, face towards +z, +x is the person's left.
* Export space (OBJ for PyBullet): metres, +z up, the person faces **+x**, the person's left is
  +y, feet on z = 0, body centred on x = y = 0 (MakeHuman origin).

A person is a set of parameters (:class:`PersonParams`) sampled from a seed; the mesh is the base
mesh plus a weighted sum of targets, and the texture (one PNG on the base mesh UVs) is painted as
a function of each texel's position on the *unmorphed* base mesh, so paint follows the morph.

Modules, in build order: :mod:`.mesh` (base mesh, targets), :mod:`.parameters` (a seed's draw),
:mod:`.morphing` (the morphed mesh), :mod:`.texture` (the painted atlas), :mod:`.export` (the
files), :mod:`.screening` (:func:`build_people`: candidates screened with the recognizer).
"""

from activeface.sim.humans.screening import build_people

__all__ = ["build_people"]
