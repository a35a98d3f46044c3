"""What the pair stages read of one capture: its decoded frames, geometry and fused scene graph."""

from __future__ import annotations

from dataclasses import dataclass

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
