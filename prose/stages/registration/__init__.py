"""Stage 6, registration (method.md §6). Import from the modules; this file re-exports nothing.

- ``register``: :func:`register`, the stage's entry point (the chain of the modules below);
- ``result``: :class:`Hypothesis`, :class:`Registration` and its artifact ``registration.json``;
- ``hypotheses``: pair hypotheses (FPFH, gravity-constrained) and the early exit;
- ``ransac``: Kabsch / Umeyama fits, seeded RANSAC, mutual nearest neighbours;
- ``descriptors``: FPFH and the per-pair descriptor voxel;
- ``gravity``: gravity-constrained (4-DOF) alignment of one instance pair;
- ``scoring``: inlier ratios, the vote, which pairs a transform aligns;
- ``icp``: whole-cloud point-to-plane ICP and its coarse / fine passes;
- ``refusal``: usable hypotheses, the winner, ambiguity, why the result falls back or is invalid;
- ``fallback``: the full-cloud fallback;
- ``scale``: Sim(3) for non-metric pairs (scale estimate, scaled ICP);
- ``phases``: wall time per phase.
"""
