"""The simulator: seeded MakeHuman people, PyBullet renders of them (the world and the env follow).

Coordinates: metres, z up. A person stands with feet on z = 0 and faces +x (their left is +y).
"""
