"""Readers of the published dataset layouts: BOP (``bop``), DenseFusion LineMOD (``linemod``,
``linemod_meta``) and NOCS REAL275 / CAMERA (``nocs``). They import nothing from the synthetic
generators."""
