"""Scene texts the cutting tests share: the 4 x 4 x 4 float64 box above the floor (y -1.95 .. -0.45) and the blade
that cuts it down the middle (x = 0.03 .. -0.04), so each test file says only what it changes."""

BOX = """
[simulation]
precision = "float64"
[object]
points_per_side = [4, 4, 4]
spacing = 0.5
center = [0.0, -1.2, 0.0]
mass = 20.0
"""
NO_SPHERE = "[sphere]\nenabled = false\n"
NO_TEXTURE = "[texture]\nenabled = false\n"
BLADE_ENDS = "[blade]\nenabled = true\na = [0.03, 1.0, -2.0]\nb = [-0.04, 1.0, 2.0]\n"


def blade(velocity: float, start: float, stop: float) -> str:
    """The [blade] table: the middle blade moving down at ``velocity`` [m/s] from ``start`` to ``stop`` [s]."""
    return BLADE_ENDS + f"velocity = [0.0, {-velocity!r}, 0.0]\nstart = {start!r}\nstop = {stop!r}\n"


# the box cut in two by the blade moving down at 8 m/s from 0.02 s (through the box by ~0.3 s), no sphere
CUT_SCENE = BOX + NO_SPHERE + NO_TEXTURE + blade(8.0, 0.02, 0.5)
