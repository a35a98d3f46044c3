"""What the pair stages read of one capture: its decoded frames, geometry and fused scene graph."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prose.io.capture import Capture
from prose.stages.fusion import Fusion
from prose.stages.geometry import Geometry
from prose.stages.scene_graph import SceneGraph


@dataclass(frozen=True)
class ParsedCapture:
    """One capture after its capture stages (decode, geometry, fusion; listing and segmentation
    live on in the fused ids). ``graph`` is its scene graph, in the geometry's frame."""

    capture: Capture
    geometry: Geometry
    fusion: Fusion

    @property
    def graph(self) -> SceneGraph:
        return self.fusion.graph

    def image_label_maps(self) -> np.ndarray:
        """(F, H, W) int32 fused node id of every image pixel (the fused label maps live on the
        geometry's pixel grid; each pixel takes its cell's): what drawing on the frames needs."""
        return self.geometry.from_grid(self.fusion.label_maps)
