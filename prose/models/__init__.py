"""Adapters of the foundation models used as released: the geometry backends (method.md §1) for
RGB-only captures — VGGT-1B, VGGT-Omega, MapAnything — and SAM 3 segmentation (``sam3``, §3).

- ``geometry_math``: the conversions (pose encoding, input grid, intrinsics, resampling,
  Sim(3) fits, windows), numpy only;
- ``reconstruction``: windows, stitching, pose alignment, scale prior (numpy only);
- ``vggt`` / ``mapanything``: the adapters; torch and the model packages are imported only
  when a network is loaded;
- ``geometry_backends``: the backends by name (specs, start-up check, adapter, network);
- ``sam3``: the SAM 3 video segmenter; ``vlm`` (+ ``vlm_parse``): the VLM client.

Nothing here imports torch at import time: the CPU install runs without it.
"""
