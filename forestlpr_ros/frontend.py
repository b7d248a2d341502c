"""The one front door from points to what the descriptor sees.

``Frontend(config).run(points)`` preprocesses a submap (denoise, ground, height, band;
forestlpr_ros.preprocessing) and rasterises its band into BEV density slices
(forestlpr_ros.bev), both from one configuration. The detector, the evaluation, the
training data, the benchmarks and the plotting tools all go through it, so what is
measured, trained on and shown is what the robot computes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from forestlpr_ros.bev import bev_slices, density
from forestlpr_ros.config import BevConfig, ForestLPRConfig, PreprocessConfig
from forestlpr_ros.preprocessing import Preprocessor, PreprocessResult


@dataclass(frozen=True)
class FrontendOutput:
    """A submap through the front end: the preprocessing result (band points, ground,
    stage times), its (S, G, G) float32 BEV slices and the time (ms) each half took."""

    result: PreprocessResult
    slices: np.ndarray
    preprocess_ms: float
    bev_ms: float


class Frontend:
    """Preprocessor and BEV rasteriser of one configuration (its ``preprocess`` and ``bev``
    sections). Bad input raises BadPointCloud from the preprocessing."""

    def __init__(
        self,
        config: ForestLPRConfig | None = None,
        *,
        preprocess: PreprocessConfig | None = None,
        bev: BevConfig | None = None,
    ) -> None:
        config = config if config is not None else ForestLPRConfig()
        self.preprocess_config = preprocess if preprocess is not None else config.preprocess
        self.bev_config = bev if bev is not None else config.bev
        self.preprocessor = Preprocessor(self.preprocess_config)
        density.warm_up()

    def run(
        self,
        points: np.ndarray,
        on_preprocessed: Callable[[PreprocessResult], None] | None = None,
    ) -> FrontendOutput:
        """(N,3) float32 points in the submap frame -> preprocessing result and slices.

        ``on_preprocessed(result)`` is called between the two halves (the detector starts
        work that needs only the preprocessing there, to run beside the rasterisation)."""
        start = time.perf_counter()
        result = self.preprocessor.run(points)
        middle = time.perf_counter()
        if on_preprocessed is not None:
            on_preprocessed(result)
            middle = time.perf_counter()
        slices = self.rasterise(result.points)
        end = time.perf_counter()
        return FrontendOutput(result, slices, (middle - start) * 1e3, (end - middle) * 1e3)

    def slices(self, points: np.ndarray) -> np.ndarray:
        """Just the (S, G, G) BEV slices of raw submap points."""
        return self.run(points).slices

    def rasterise(self, band_points: np.ndarray) -> np.ndarray:
        """BEV slices of already height-normalised band points (M,3)."""
        return bev_slices(band_points, self.bev_config)
