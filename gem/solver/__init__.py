"""The quasi-static granular element method (Kishino; 3-D spheres after Akaizawa et al.).

Data flow: :mod:`.kinematics` (contact geometry, forces, return mapping and the
per-contact tangent) → :mod:`.assembly` (the global stiffness over the unknowns of a
stage: internal DOFs and the three boundary strains) → :mod:`.newton` (equilibrium of
one stage by Newton–Raphson) → :mod:`.path` (stage after stage, sub-stepping, end of path).
"""
