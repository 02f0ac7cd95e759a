"""Synthetic data in the published layouts: procedural meshes (``meshes``, ``category_meshes``),
the ray caster (``raycast``) and renderer (``render``), view poses (``poses``), and the scene
writers (``bop_scenes``: BOP / LineMOD-like objects; ``nocs_scenes``: NOCS category scenes and
videos)."""
