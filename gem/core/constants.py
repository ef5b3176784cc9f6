"""Names and numbers that several layers share (one definition each).

The paper's values are those of Akaizawa, Kishino & Wu (see docs/model.md §1); the
committed scenes under ``reference_runs/scenes/`` carry the same numbers as data.
"""

ENGINES = ("gem", "yade", "liggghts")  # every engine ``gemwb run --engine`` accepts
DEM_ENGINES = ("yade", "liggghts")  # the time-stepping ones (shared DEM layer)

PAPER_MU_SIGMAS = (-1.0, -0.5, 0.0, 0.5, 1.0)  # the paper's Fig. 3 load paths (Lode μσ)
PAPER_KN = 142.2  # kgf/cm, normal contact stiffness of the paper's tests
PAPER_KT = 99.54  # kgf/cm, tangential contact stiffness
PAPER_FRICTION_DEG = 25.0  # inter-particle friction angle
