"""The ground of the procedural world: smooth, unbounded relief from random plane waves."""

from __future__ import annotations

import math

import numpy as np

from forestlpr_ros.sim import meshes
from forestlpr_ros.sim.config import TerrainConfig
from forestlpr_ros.sim.seeding import (
    STREAM_TERRAIN,
    hash_uniform,
    make_rng,
)


class FourierField:
    """Sum of random plane waves: smooth, unbounded, cheap to evaluate anywhere.

    ``value(x, y)`` and ``gradient(x, y)`` for arrays of world coordinates (metres).
    """

    def __init__(
        self,
        rng: np.random.Generator,
        modes: int,
        wavelengths: tuple[float, float],
        amplitude_exponent: float = 1.0,
    ) -> None:
        low, high = np.log(wavelengths[0]), np.log(wavelengths[1])
        wavelength = np.exp(rng.uniform(low, high, modes))
        direction = rng.uniform(0.0, 2.0 * np.pi, modes)
        self.phase = rng.uniform(0.0, 2.0 * np.pi, modes)
        wavenumber = 2.0 * np.pi / wavelength
        self.kx = wavenumber * np.cos(direction)
        self.ky = wavenumber * np.sin(direction)
        self.amplitude = wavelength**amplitude_exponent

    def scale_to_std(self, std: float) -> None:
        """Scale so the field's standard deviation is ``std``."""
        current = math.sqrt(float(np.sum(self.amplitude**2)) / 2.0)
        self.amplitude = self.amplitude * (std / current if current > 0 else 0.0)

    def scale_to_slope_std(self, std: float) -> None:
        """Scale so each slope component (dz/dx, dz/dy) has standard deviation ``std``."""
        k2 = self.kx**2 + self.ky**2
        current = math.sqrt(float(np.sum(self.amplitude**2 * k2)) / 4.0)
        self.amplitude = self.amplitude * (std / current if current > 0 else 0.0)

    def value(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.phase
        return (np.cos(arg) * self.amplitude).sum(axis=-1)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.phase
        s = -np.sin(arg) * self.amplitude
        return (s * self.kx).sum(axis=-1), (s * self.ky).sum(axis=-1)


class Terrain:
    """The ground: smooth relief + roughness on a lattice, piecewise linear in between.

    ``height(x, y)`` is exactly the surface the mesh of :meth:`mesh` shows; ``gradient`` is
    the smooth relief's slope (what a platform's attitude follows).
    """

    def __init__(self, config: TerrainConfig, seed: int) -> None:
        self.config = config
        self.seed = seed
        self.resolution = config.resolution_m
        rng = make_rng(seed, STREAM_TERRAIN)
        self.relief = FourierField(rng, config.relief_modes, config.relief_wavelength)
        # the 99.9th percentile of a Rayleigh slope magnitude is 3.72 sigma
        self.relief.scale_to_slope_std(math.tan(math.radians(config.max_slope_deg)) / 3.72)
        self.roughness = FourierField(rng, 24, config.roughness_wavelength)
        self.roughness.scale_to_std(config.roughness_m)

    def lattice_heights(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """Heights at lattice points ``(ix * res, iy * res)`` (integer arrays)."""
        x = ix * self.resolution
        y = iy * self.resolution
        micro = (hash_uniform(self.seed, ix, iy, 17) - 0.5) * (
            self.config.micro_roughness_m * math.sqrt(12.0)
        )
        return self.relief.value(x, y) + self.roughness.value(x, y) + micro

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height (m) under world points ``x``, ``y`` (any matching shapes)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        gx = x / self.resolution
        gy = y / self.resolution
        ix = np.floor(gx).astype(np.int64)
        iy = np.floor(gy).astype(np.int64)
        u = gx - ix
        v = gy - iy
        h00 = self.lattice_heights(ix, iy)
        h10 = self.lattice_heights(ix + 1, iy)
        h01 = self.lattice_heights(ix, iy + 1)
        h11 = self.lattice_heights(ix + 1, iy + 1)
        lower = u + v <= 1.0
        low = h00 + u * (h10 - h00) + v * (h01 - h00)
        high = h11 + (1.0 - u) * (h01 - h11) + (1.0 - v) * (h10 - h11)
        return np.where(lower, low, high)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Slope (dz/dx, dz/dy) of the smooth relief (roughness left out)."""
        return self.relief.gradient(x, y)

    def mesh(self, x0: float, y0: float, x1: float, y1: float) -> meshes.Mesh:
        """The lattice-aligned height-field mesh covering [x0, x1] x [y0, y1]."""
        res = self.resolution
        ix = np.arange(math.floor(x0 / res + 1e-9), math.ceil(x1 / res - 1e-9) + 1)
        iy = np.arange(math.floor(y0 / res + 1e-9), math.ceil(y1 / res - 1e-9) + 1)
        gx, gy = np.meshgrid(ix, iy, indexing='ij')
        return meshes.grid(ix * res, iy * res, self.lattice_heights(gx, gy))
