"""Synthetic registration pairs with exact ground truth (docs/formats.md, "Synthetic pairs").

``render_pair(out_dir, seed, conf)`` furnishes one room per seed with open3d primitives, walks
two egocentric RGB-D captures through it, moves and removes a few objects between them, puts the
source capture in its own random frame and writes two capture bundles plus ``gt.json``. The
output is a function of ``(seed, conf)`` only: the same inputs give the same bytes.

Frames. The reference world has z up and the floor at z = 0, the room centred on the origin.
The source world is ``X_src = s * (R_G @ X_ref + t_G)`` with ``s = conf.source_scale``, so the
ground truth ``T_ref_src`` (``X_ref = T_ref_src @ X_src``) is ``[[R_G^T / s, -R_G^T t_G], [0, 1]]``
(rigid when ``s == 1``). Never identity: method.md lists identity ground truth as a trap.

Shared view ("overlap"). Each walk looks across a yaw range of ``sweep_deg`` (so it sees an
azimuth arc of ``sweep_deg + fov_deg``); the source arc is shifted from the reference arc by about
``(1 - overlap)`` of that length and starts from a different path. The shared view is measured on
a 64x48 preview render of both walks in the reference world, on object surfaces only (walls and
floor are seen from everywhere and would make every pair look overlapping): the mean over the
two captures of the fraction of their object-occupied 10 cm voxels that the other capture also
sees (a moved object does not count as shared). Among 14 candidate source walks the one closest
to ``conf.overlap`` is kept; gt.json reports the measured value.

Layout: ``config`` (SynthConfig), ``objects`` (materials and object builders), ``layout``
(footprints and pose sampling), ``room`` (furnishing and scene changes), ``render`` (ray casting,
shading, depth corruption), ``walks`` (camera walks and overlap), ``bundle`` (files and ground
truth), ``pair`` (the entry points). This ``__init__`` is the package's documented public API;
the modules import one another directly, never this package.
"""

from prose.eval.synth.config import FRAME_INTERVAL_S, GT_VERSION, SynthConfig
from prose.eval.synth.pair import main_synth, render_pair

__all__ = ["FRAME_INTERVAL_S", "GT_VERSION", "SynthConfig", "main_synth", "render_pair"]
