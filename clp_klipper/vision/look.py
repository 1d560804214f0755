"""A normal look learned per print: what this filament, light and camera look like when clean.

One layer's own statistics decide its auto cut-off (detect.py): the darkest clean texture
(the `auto_tail` quantile of the ratio to the local normal look) less `auto_gap`. On one layer
that estimate is noisy, and a layer full of small defects drags it down. A print keeps its
filament, light and camera, so the controller learns it from the layers it judged clean
(count 0, or under the threshold in shadow mode) and uses the learned value for the layers
after: `NormalLook.update(detection)` after each inspection, `NormalLook.settings(base)` for
the next. `clp replay` replays the same learning in layer order.

Pure: numbers in, numbers out.
"""
from __future__ import annotations

import dataclasses
import statistics
from dataclasses import dataclass, field


@dataclass
class NormalLook:
    min_layers: int = 3            # clean layers needed before the learned look is used
    max_layers: int = 20           # learn from the first this many clean layers, then keep it
    tails: list[float] = field(default_factory=list)
    textures: list[float] = field(default_factory=list)
    from_layers: list[int] = field(default_factory=list)

    def update(self, det, layer: int | None = None, clean: bool | None = None) -> bool:
        """Learn from a judged detection when it is clean (`clean`: the caller's verdict, e.g.
        under the threshold in shadow mode; default: no defect at all). Returns True if used."""
        if len(self.tails) >= self.max_layers or not getattr(det, "judged", False):
            return False
        look = getattr(det, "normal_look", None) or {}
        tail = look.get("layer_tail")
        if tail is None:
            return False
        if clean is None:
            clean = (getattr(det, "count", None) or 0) == 0
        if not clean:
            return False
        self.tails.append(float(tail))
        self.textures.append(float(look.get("texture", 0.0)))
        if layer is not None:
            self.from_layers.append(int(layer))
        return True

    @property
    def ready(self) -> bool:
        return len(self.tails) >= self.min_layers

    def cutoffs(self) -> dict | None:
        """{"tail": the median clean-texture tail (ratio to the normal look)} once ready."""
        if not self.ready:
            return None
        return {"tail": round(statistics.median(self.tails), 4), "texture": round(statistics.median(self.textures), 4),
                "layers": len(self.tails)}

    def settings(self, base):
        """`base` DetectSettings with the learned look (unchanged until ready, or in fixed mode)."""
        c = self.cutoffs()
        if c is None or getattr(base, "mode", "auto") != "auto":
            return base
        return dataclasses.replace(base, learned={"tail": c["tail"]})

    def to_dict(self) -> dict:
        c = self.cutoffs()
        return {"ready": self.ready, "layers": len(self.tails), "from_layers": list(self.from_layers),
                **({"tail": c["tail"], "texture": c["texture"]} if c else {})}
